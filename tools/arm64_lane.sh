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
# The root (debootstrap bookworm minbase + python3-venv) and its venv are cached under .arm64/
# (ignored): the root is built once, the venv again only when pyproject.toml changes; the source is
# copied in fresh every run. Prints the time of each step.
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
    step "debootstrap arm64 bookworm from $(mirror)"
    debootstrap --arch arm64 --variant=minbase --include=python3,python3-venv bookworm \
        "$ROOT" "$(mirror)"
    touch "$ROOT/.complete"
fi
cp /etc/ssl/certs/ca-certificates.crt "$ROOT/etc/ssl/certs/ca-certificates.crt" 2>/dev/null \
    || { mkdir -p "$ROOT/etc/ssl/certs"; cp /etc/ssl/certs/ca-certificates.crt "$ROOT/etc/ssl/certs/"; }
cp /etc/resolv.conf "$ROOT/etc/resolv.conf"
took "arm64 root" $t0

unmount_root
mount -t proc proc "$ROOT/proc"
trap unmount_root EXIT
in_root() { chroot "$ROOT" env -i HOME=/root PATH=/venv/bin:/usr/bin:/bin LANG=C.UTF-8 \
            PIP_DISABLE_PIP_VERSION_CHECK=1 SSL_CERT_FILE=/etc/ssl/certs/ca-certificates.crt "$@"; }
in_root uname -m | grep -qx aarch64 || { step "error: the root does not run as aarch64"; exit 1; }

# 4. The source (tracked and untracked files git does not ignore), and the edge install from
# aarch64 wheels (no torch), again only when pyproject.toml changed.
t0=$SECONDS
rm -rf "$ROOT/src"
mkdir -p "$ROOT/src"
git ls-files -co --exclude-standard -z | xargs -0 -I{} sh -c 'test -e "{}" && echo "{}"' \
    | tar -cf - -T - | tar -xf - -C "$ROOT/src"
stamp=$(sha256sum pyproject.toml | cut -c1-16)
if [ "$(cat "$ROOT/venv/.installed" 2>/dev/null)" != "$stamp" ]; then
    rm -rf "$ROOT/venv"
    in_root python3 -m venv /venv
    in_root /venv/bin/pip install -q --upgrade pip
    in_root /venv/bin/pip install -q '/src[test]'
    echo "$stamp" > "$ROOT/venv/.installed"
else
    in_root /venv/bin/pip install -q --no-deps --force-reinstall /src
fi
in_root /venv/bin/python -c "import importlib.util as u, sys; \
    sys.exit('torch is installed: not an edge install' if u.find_spec('torch') else 0)"
took "edge install" $t0
in_root /venv/bin/python -m stlstm.runtime.core.cpu

# 5. The stated subset of the edge tests, against the installed package.
t0=$SECONDS
in_root sh -c "cd /src && /venv/bin/python -m pytest -q -p no:cacheprovider -m 'not torch' ${TESTS[*]}"
took "edge tests (${TESTS[*]})" $t0

# 6. Logs recorded here on x86 (the synthetic drive, fp32 and INT8 shipped CH2 model), replayed
# there with the same model; stlstm-replay fails when any output differs beyond the contract's
# tolerance.
t0=$SECONDS
mkdir -p "$ROOT/logs"
assets_arm=$(in_root /venv/bin/python -c \
    "import pathlib, stlstm.runtime as r; print(pathlib.Path(r.__file__).parent / 'assets')")
for model in stlstm-edge-ch2.onnx stlstm-edge-ch2.int8.onnx; do
    log="$ROOT/logs/x86-$model.mcap"
    rm -f "$log"
    "$REPO/.venv/bin/stlstm-run" --model "runtime/assets/$model" --synthetic --fast \
        --max-frames "$REPLAY_FRAMES" --can-interface virtual --can-channel arm64-lane \
        --mcap "$log" >/dev/null
    tol=$("$PY" -c "import sys; from stlstm.runtime.core.contract import read_contract_file; \
print(read_contract_file(sys.argv[1]).selftest_tol_deg)" "runtime/assets/$model")
    step "replay of $REPLAY_FRAMES frames recorded on x86 with $model (tolerance $tol deg)"
    in_root /venv/bin/stlstm-replay --model "$assets_arm/$model" --tol-deg "$tol" \
        "/logs/x86-$model.mcap"
done
took "x86 log replays" $t0
step "passed in $((SECONDS - t_start)) s (correctness only: timings under emulation mean nothing)"
