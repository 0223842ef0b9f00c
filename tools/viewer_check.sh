#!/usr/bin/env bash
# Check run logs the way Foxglove Studio reads them: installs tools/viewer_check's pinned npm
# packages (@mcap/core's indexed reader, Foxglove Studio's own parseJsonSchema from
# @foxglove/studio-base 1.48.0, protobufjs) once, then runs check.mjs on every file given.
#   bash tools/viewer_check.sh logs/run-*.mcap      # one JSON line per file; exit 0 = all fine
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)/viewer_check"
if [ ! -d "$here/node_modules/@foxglove/studio-base" ]; then
    npm ci --prefix "$here" --no-audit --no-fund --loglevel=error >&2
fi
exec node "$here/check.mjs" "$@"
