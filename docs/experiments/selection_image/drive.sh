#!/bin/bash
# phases: one seed over the 4 targets at a time (a stop leaves every target covered)
cd "$(dirname "$0")/../../.."  # the repository root
export OMP_NUM_THREADS=1
for s in 0 1 2; do
  echo "=== seed $s start $(date -u +%T) load $(cut -d' ' -f1-3 /proc/loadavg)"
  /usr/bin/time -v nice -n 19 .venv/bin/fleet experiments selection --seeds $s --workers 1 --out docs/experiments/selection_image --json > /tmp/sel2/seed$s.json 2> /tmp/sel2/seed$s.log
  echo "=== seed $s end $(date -u +%T) rc $? load $(cut -d' ' -f1-3 /proc/loadavg)"
done
