#!/usr/bin/env bash
# tools/soak.sh MINUTES [OUT_DIR]: stlstm-run for MINUTES on the synthetic drive (shipped model,
# 20 Hz, MCAP with JPEG frames, python-can's virtual bus), niced, sampling every SAMPLE_S
# seconds its resident memory (VmRSS), the log's size on disk and its file count; at the end,
# the run's summary and, per minute, the frames and log steps dropped, read back from the logs
# (tools/soak_report.py). Memory must stay flat: the MCAP writer's chunk index grows with
# every chunk of a file, and --max-log-mb (MAX_LOG_MB, default 256 here) rotates to a new file.
#   tools/soak.sh 30 runs/soak       # the README's figures
set -euo pipefail
minutes=${1:?usage: tools/soak.sh MINUTES [OUT_DIR]}
out=${2:-runs/soak}
python=${PYTHON:-.venv/bin/python}
sample_s=${SAMPLE_S:-30}
max_log_mb=${MAX_LOG_MB:-256}
rate_hz=20
mkdir -p "$out/logs"
rm -f "$out"/logs/*.mcap
frames=$(( minutes * 60 * rate_hz + 10 * rate_hz ))
echo "soak: ${minutes} min, logs in $out/logs (rotating at ${max_log_mb} MB), load $(cut -d' ' -f1-3 /proc/loadavg)"
nice -n 10 "$python" -m stlstm.runtime.cli --can-interface virtual --can-channel "soak-$$" \
    --synthetic-frames "$frames" --duration $(( minutes * 60 )) \
    --mcap "$out/logs/soak-000.mcap" --max-log-mb "$max_log_mb" > "$out/run.log" 2>&1 &
pid=$!
trap 'kill "$pid" 2>/dev/null || true' EXIT
start=$(date +%s)
printf '%8s %10s %10s %6s\n' t_s rss_mib log_mb files | tee "$out/samples.txt"
while kill -0 "$pid" 2>/dev/null; do
    rss_kb=$(awk '/^VmRSS:/ {print $2}' "/proc/$pid/status" 2>/dev/null || echo 0)
    log_kb=$(du -sk "$out/logs" | cut -f1)
    files=$(find "$out/logs" -name '*.mcap' | wc -l)
    awk -v t=$(( $(date +%s) - start )) -v r="$rss_kb" -v l="$log_kb" -v f="$files" \
        'BEGIN { printf "%8d %10.1f %10.1f %6d\n", t, r / 1024, l / 1024, f }' \
        | tee -a "$out/samples.txt"
    sleep "$sample_s"
done
trap - EXIT
rc=0
wait "$pid" || rc=$?
cat "$out/run.log"
"$python" tools/soak_report.py "$out/logs" "$out/samples.txt"
exit "$rc"
