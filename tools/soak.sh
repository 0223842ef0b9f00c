#!/usr/bin/env bash
# tools/soak.sh MINUTES [OUT_DIR]: stlstm-run for MINUTES on the synthetic drive (shipped model,
# 20 Hz, MCAP with JPEG frames), its bus owner a process of its own on python-can's
# udp_multicast (a bus between processes; no CAN support needed), heard by an independent
# listener in a third process that records each frame's arrival on its own monotonic clock.
# Niced; samples every SAMPLE_S seconds the resident memory (VmRSS) of the model process and
# of the bus owner, the log's size on disk and its file count; at the end, the run's summary,
# the listener's longest silence between command frames, per minute the frames and log steps
# dropped read back from the logs, and the memory trends (tools/soak_report.py). Memory must
# stay flat: the MCAP writer's chunk index grows with every chunk of a file, and --max-log-mb
# (MAX_LOG_MB, default 256 here) rotates to a new file.
#   tools/soak.sh 30 runs/soak       # the figures in docs/bus-owner.md
set -euo pipefail
minutes=${1:?usage: tools/soak.sh MINUTES [OUT_DIR]}
out=${2:-runs/soak}
python=${PYTHON:-.venv/bin/python}
sample_s=${SAMPLE_S:-30}
max_log_mb=${MAX_LOG_MB:-256}
rate_hz=20
group=239.74.163.2  # udp_multicast's IPv4 default group
port=${PORT:-$(( 20000 + $$ % 20000 ))}
mkdir -p "$out/logs"
rm -f "$out"/logs/*.mcap "$out/heard.jsonl"
frames=$(( minutes * 60 * rate_hz + 10 * rate_hz ))
echo "soak: ${minutes} min, logs in $out/logs (rotating at ${max_log_mb} MB), load $(cut -d' ' -f1-3 /proc/loadavg)"
listener=$("$python" -c 'from stlstm.runtime.hil.owner_faults import LISTENER; print(LISTENER)')
"$python" -c "$listener" "$group" "$out/heard.jsonl" "$port" > "$out/listener.log" 2>&1 &
listener_pid=$!
until grep -q ready "$out/listener.log" 2>/dev/null; do
    kill -0 "$listener_pid" 2>/dev/null || { cat "$out/listener.log"; exit 2; }
    sleep 0.2
done
nice -n 10 "$python" -m stlstm.runtime.cli --can-interface udp_multicast --can-channel "$group" \
    --can-arg "port=$port" --synthetic-frames "$frames" --duration $(( minutes * 60 )) \
    --mcap "$out/logs/soak-000.mcap" --max-log-mb "$max_log_mb" > "$out/run.log" 2>&1 &
pid=$!
trap 'kill "$pid" "$listener_pid" 2>/dev/null || true' EXIT
rss_mib() { awk '/^VmRSS:/ {printf "%.1f", $2 / 1024; found = 1} END {if (!found) print 0}' "/proc/$1/status" 2>/dev/null || echo 0; }
start=$(date +%s)
printf '%8s %10s %10s %6s %10s\n' t_s rss_mib log_mb files owner_mib | tee "$out/samples.txt"
while kill -0 "$pid" 2>/dev/null; do
    owner=$(pgrep -f -P "$pid" stlstm.runtime.owner.process | head -n1 || true)
    log_kb=$(du -sk "$out/logs" | cut -f1)
    files=$(find "$out/logs" -name '*.mcap' | wc -l)
    awk -v t=$(( $(date +%s) - start )) -v r="$(rss_mib "$pid")" -v l="$log_kb" -v f="$files" \
        -v o="$( [ -n "$owner" ] && rss_mib "$owner" || echo 0)" \
        'BEGIN { printf "%8d %10.1f %10.1f %6d %10.1f\n", t, r, l / 1024, f, o }' \
        | tee -a "$out/samples.txt"
    sleep "$sample_s"
done
rc=0
wait "$pid" || rc=$?
sleep 0.5  # the last STOPPED frames reach the listener
kill "$listener_pid" 2>/dev/null || true
wait "$listener_pid" 2>/dev/null || true
trap - EXIT
cat "$out/run.log"
"$python" tools/soak_report.py "$out/logs" "$out/samples.txt" "$out/heard.jsonl"
exit "$rc"
