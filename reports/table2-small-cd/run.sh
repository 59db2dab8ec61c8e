#!/bin/bash
# Table 2 pipeline on a category-disjoint medium cache (helper variants)
set -e
cd /work/wt-variants
export PYTHONPATH=$PWD QMSR_ORACLE_HOME=/work/data
PY="nice /work/main/.venv/bin/python -m qmsr_oracle.cli"
D=/work/data/variants/cd-small
step() { echo "== $(date -u +%T) load $(cut -d' ' -f1-3 /proc/loadavg): $*"; /usr/bin/time -f "   %e s wall, %M KB peak RSS" "$@"; }
step $PY synth --preset small --seed 0 --split-mode category-disjoint --out $D/small-cd-seed0.h5 --quiet
step $PY reduce --cache $D/small-cd-seed0.h5 --out $D/small-cd-seed0.stats.h5 --quiet
step $PY solve --cache $D/small-cd-seed0.stats.h5 --space single --split train --out $D/targets-train.h5 --quiet
step $PY train --cache $D/small-cd-seed0.h5 --targets $D/targets-train.h5 --out $D/router-mask --category-disjoint --quiet
step $PY evaluate --cache $D/small-cd-seed0.h5 --router $D/router-mask --by-category-split --json --quiet > $D/eval-mask.json
step $PY evaluate --cache $D/small-cd-seed0.h5 --router $D/router-mask --by-category-split --quiet > $D/eval-mask.txt
echo "== $(date -u +%T) done"
