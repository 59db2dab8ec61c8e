#!/bin/bash
# Table 2 pipeline on a category-disjoint medium cache (helper variants)
set -e
cd /work/wt-variants
export PYTHONPATH=$PWD QMSR_ORACLE_HOME=/work/data
PY="nice /work/main/.venv/bin/python -m qmsr_oracle.cli"
D=/work/data/variants/cd
step() { echo "== $(date -u +%T) load $(cut -d' ' -f1-3 /proc/loadavg): $*"; /usr/bin/time -f "   %e s wall, %M KB peak RSS" "$@"; }
step $PY synth --preset medium --seed 0 --split-mode category-disjoint --out $D/medium-cd-seed0.h5 --quiet
step $PY reduce --cache $D/medium-cd-seed0.h5 --out $D/medium-cd-seed0.stats.h5 --quiet
step $PY solve --cache $D/medium-cd-seed0.stats.h5 --space single --split train --out $D/targets-train.h5 --quiet
step $PY train --cache $D/medium-cd-seed0.h5 --targets $D/targets-train.h5 --out $D/router-mask --category-disjoint --quiet
step $PY evaluate --cache $D/medium-cd-seed0.h5 --router $D/router-mask --by-category-split --json --quiet > $D/eval-mask.json
step $PY evaluate --cache $D/medium-cd-seed0.h5 --router $D/router-mask --by-category-split --quiet > $D/eval-mask.txt
echo "== $(date -u +%T) done"
# then (the 6-epoch default train above was stopped: it did not fit the session at load 15-18):
# step $PY train --cache $D/medium-cd-seed0.h5 --targets $D/targets-train.h5 --out $D/router-mask --category-disjoint --epochs 2
# step $PY evaluate --cache $D/medium-cd-seed0.h5 --router $D/router-mask --by-category-split --json --quiet > $D/eval-mask.json
