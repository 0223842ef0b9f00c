#!/usr/bin/env bash
# The aarch64 lane (`make test-arm64`, called by .ci/run): the edge install and a stated subset of
# the edge tests in an arm64 Debian root under qemu-user-static, then logs recorded here on x86
# replayed there through the fp32 and the INT8 shipped model.
#
#   bash tools/arm64_lane.sh       (as root, after `make setup` made .venv: it records the x86 logs)
#
# CORRECTNESS ONLY: every instruction runs under qemu's emulation, so any time the lane prints
# (the tests', the replay's) says nothing about an ARM car computer's speed.
#
# Built without running anything emulated but the tests: the root is debootstrap's first stage
# (host-native: it resolves, downloads and unpacks the packages) with every downloaded package
# extracted too (dpkg-deb -x; no maintainer script runs, which a Python userland does not need);
# the aarch64 wheels are installed by the host's pip for the root's Python (--platform, --target),
# not by an emulated pip. Both are cached under .arm64/ (ignored): the root once, the wheels again
# when pyproject.toml changes; the project's own wheel and its source are fresh every run. Prints
# the time of each step.
set -euo pipefail
cd "$(dirname "$0")/.."
REPO="$(pwd)"
CACHE="${ARM64_CACHE:-$REPO/.arm64}"
ROOT="$CACHE/root"
PY="$REPO/.venv/bin/python"
APT=(apt-get -y -q -o DPkg::Lock::Timeout=300)
export DEBIAN_FRONTEND=noninteractive
# The edge tests that run under emulation (the whole edge suite would take hours there): the CPU
# report, the model file and its contract and self-test, the runner (unrolled and streaming), the
# shipped models, preprocessing and the replay.
TESTS=(tests/runtime/core tests/runtime/test_selftest.py
       tests/runtime/test_model_file.py tests/runtime/test_runner.py
       tests/runtime/test_shipped_model.py tests/runtime/test_shipped_ch2_model.py)
# ...but not the shipped model's accuracy on a fresh 900-frame synthetic drive nor the long split
# parity runs (minutes each under emulation; numerics equal to x86 are what this lane checks, by
# the self-test and the replays).
SKIP=(--deselect tests/runtime/test_shipped_model.py::test_beats_the_zero_predictor_on_fresh_clips
      --deselect tests/runtime/test_shipped_model.py::test_int8_if_shipped_also_beats_zero
      --deselect tests/runtime/test_shipped_model.py::test_the_shipped_runner_matches_unrolled_on_fresh_frames
      --deselect tests/runtime/test_shipped_ch2_model.py::test_the_shipped_runner_matches_unrolled)
# (the last: 100 frames through the CH2 split and its unrolled graph, 13 minutes emulated; the
# x86 log replays below drive the same split through stlstm-replay)
REPLAY_FRAMES="${ARM64_REPLAY_FRAMES:-40}"

t_start=$SECONDS
step() { echo "arm64: $*"; }
took() { step "$1 took $((SECONDS - $2)) s"; }
step "correctness only: timings under qemu-user emulation mean nothing"
[ -x "$PY" ] || { step "error: no $PY (run 'make setup' first)"; exit 2; }

# 1. qemu-user-static and debootstrap, only when missing.
t0=$SECONDS
if ! command -v qemu-aarch64-static >/dev/null || ! command -v debootstrap >/dev/null; then
    "${APT[@]}" update
    "${APT[@]}" install --no-install-recommends qemu-user-static debootstrap
fi
took "packages" $t0

# 2. binfmt_misc: the kernel hands aarch64 ELF files to qemu-aarch64-static.
mountpoint -q /proc/sys/fs/binfmt_misc \
    || mount -t binfmt_misc binfmt_misc /proc/sys/fs/binfmt_misc
if [ ! -e /proc/sys/fs/binfmt_misc/qemu-aarch64 ]; then
    conf=/usr/lib/binfmt.d/qemu-aarch64.conf
    [ -f "$conf" ] || { step "error: no $conf (qemu-user-static's binfmt entry)"; exit 2; }
    cat "$conf" > /proc/sys/fs/binfmt_misc/register
fi

# 3. The arm64 root, once: the Debian mirror apt's own sources name.
mirror() {
    local uri
    uri=$(grep -hE '^URIs:' /etc/apt/sources.list.d/*.sources 2>/dev/null \
          | awk '{print $2}' | grep -E '/debian/?$' | head -1 || true)
    [ -n "$uri" ] || uri=$(grep -hE '^deb ' /etc/apt/sources.list 2>/dev/null \
          | awk '{print $2}' | grep -E '/debian/?$' | head -1 || true)
    echo "${uri:-http://deb.debian.org/debian}"
}
t0=$SECONDS
unmount_root() {  # what debootstrap or an interrupted run left mounted in the root
    for m in proc sys dev/pts dev; do
        mountpoint -q "$ROOT/$m" 2>/dev/null && umount -l "$ROOT/$m" || true
    done
}
if [ ! -f "$ROOT/.complete" ]; then
    unmount_root
    rm -rf --one-file-system "$ROOT"
    mkdir -p "$CACHE"
    step "debootstrap (first stage) arm64 bookworm from $(mirror)"
    debootstrap --foreign --arch arm64 --variant=minbase --include=python3 bookworm \
        "$ROOT" "$(mirror)"
    for deb in "$ROOT"/var/cache/apt/archives/*.deb; do dpkg-deb -x "$deb" "$ROOT"; done
    rm -f "$ROOT"/var/cache/apt/archives/*.deb
    mkdir -p "$ROOT/tmp" && chmod 1777 "$ROOT/tmp"
    touch "$ROOT/.complete"
fi
cp /etc/ssl/certs/ca-certificates.crt "$ROOT/etc/ssl/certs/ca-certificates.crt" 2>/dev/null \
    || { mkdir -p "$ROOT/etc/ssl/certs"; cp /etc/ssl/certs/ca-certificates.crt "$ROOT/etc/ssl/certs/"; }
cp /etc/resolv.conf "$ROOT/etc/resolv.conf"
took "arm64 root" $t0

unmount_root
mount -t proc proc "$ROOT/proc"
# No sysfs: onnxruntime's cpuinfo would read the host's x86 CPU there and crash under qemu;
# without it, it warns that it cannot read the CPU lists and runs.
trap unmount_root EXIT
in_root() { chroot "$ROOT" /usr/bin/env -i HOME=/root PATH=/usr/bin:/bin LANG=C.UTF-8 \
            PYTHONPATH=/site/stlstm:/site/deps "$@"; }
in_root uname -m | grep -qx aarch64 || { step "error: the root does not run as aarch64"; exit 1; }

# 4. The source (tracked and untracked files git does not ignore), and the edge install: the
# aarch64 wheels of the edge dependencies and the test extra (no torch) for the root's CPython
# 3.11, installed by the host's pip into /site/deps (again only when pyproject.toml changed), and
# the project's wheel, built here, into /site/stlstm.
t0=$SECONDS
rm -rf "$ROOT/src"
mkdir -p "$ROOT/src"
git ls-files -co --exclude-standard -z | xargs -0 -I{} sh -c 'test -e "{}" && echo "{}"' \
    | tar -cf - -T - | tar -xf - -C "$ROOT/src"
wheels="$CACHE/wheel"
rm -rf "$wheels" "$ROOT/site/stlstm"
"$PY" -m pip wheel -q --no-deps --no-build-isolation "$ROOT/src" -w "$wheels"
wheel=$(ls "$wheels"/stlstm-*.whl)
cross=(--platform manylinux_2_28_aarch64 --platform manylinux_2_17_aarch64
       --platform manylinux2014_aarch64 --only-binary=:all: --python-version 3.11
       --implementation cp --abi cp311)
stamp=$(sha256sum pyproject.toml | cut -c1-16)
if [ "$(cat "$ROOT/site/deps/.installed" 2>/dev/null)" != "$stamp" ]; then
    rm -rf "$ROOT/site/deps"
    "$PY" -m pip install -q --disable-pip-version-check --target "$ROOT/site/deps" "${cross[@]}" \
        "$wheel[test]"
    rm -rf "$ROOT"/site/deps/stlstm "$ROOT"/site/deps/stlstm-*.dist-info
    echo "$stamp" > "$ROOT/site/deps/.installed"
fi
"$PY" -m pip install -q --disable-pip-version-check --no-deps --target "$ROOT/site/stlstm" \
    "${cross[@]}" "$wheel"
in_root python3 -c "import importlib.util as u, sys; \
    sys.exit('torch is installed: not an edge install' if u.find_spec('torch') else 0)"
took "edge install" $t0
in_root python3 -m stlstm.runtime.core.cpu

# 5. The stated subset of the edge tests, against the installed package.
t0=$SECONDS
in_root sh -c "cd /src && python3 -m pytest -q -p no:cacheprovider --durations=5 -m 'not torch' ${SKIP[*]} ${TESTS[*]}"
took "edge tests (${TESTS[*]})" $t0

# 6. Logs recorded here on x86 (the synthetic drive, fp32 and INT8 shipped CH2 model), replayed
# there with the same model; stlstm-replay fails when any output differs beyond the contract's
# tolerance.
t0=$SECONDS
mkdir -p "$ROOT/logs"
assets_arm=$(in_root python3 -c \
    "import pathlib, stlstm.runtime as r; print(pathlib.Path(r.__file__).parent / 'assets')")
for model in stlstm-edge-ch2.onnx stlstm-edge-ch2.int8.onnx; do
    log="$ROOT/logs/x86-$model.mcap"
    rm -f "$log"
    "$REPO/.venv/bin/stlstm-run" --model "runtime/assets/$model" --synthetic --fast \
        --max-frames "$REPLAY_FRAMES" --can-interface virtual --can-channel arm64-lane \
        --mcap "$log" >/dev/null
    tol=$("$PY" -c "import sys; from stlstm.runtime.model_file import read_graph_file; \
print(read_graph_file(sys.argv[1], 'unrolled').contract.selftest_tol_deg)" "runtime/assets/$model")
    step "replay of $REPLAY_FRAMES frames recorded on x86 with $model (tolerance $tol deg)"
    in_root python3 -m stlstm.runtime.replay --model "$assets_arm/$model" --tol-deg "$tol" \
        "/logs/x86-$model.mcap"
done
took "x86 log replays" $t0
step "passed in $((SECONDS - t_start)) s (correctness only: timings under emulation mean nothing)"
