#!/usr/bin/env bash
# Set up (if needed) and reproduce the paper's studies (and the studies beyond it) into results/.
# Pass --quick for a smoke run (every study in one Python process, about a minute of CPU); the full run starts
# one process per study. ARRL_RESULTS=DIR writes elsewhere; ARRL_THREADS=N sets every study's --threads (torch
# threads, default 1). Every study runs even when an earlier one fails; the last lines are one pass/fail line
# per study, and the exit status is non-zero when any study failed. The list of studies: tools/reproduce.py.
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
OUT="${ARRL_RESULTS:-$ROOT/results}"
QUICK=""
for a in "$@"; do [ "$a" = "--quick" ] && QUICK="--quick"; done
if [ -n "$QUICK" ]; then
  exec python tools/reproduce.py --quick --out "$OUT" --threads "${ARRL_THREADS:-1}"
fi
exec python tools/reproduce.py --processes --out "$OUT" --threads "${ARRL_THREADS:-1}"
