#!/bin/bash
# Table 2 on a category-disjoint `medium` cache with the default training (issue 11 §2).
# The cache was made once with `synth` (first line; 196 s at load 11-18, Dec 16); the rest ran on Dec 17
# (run.log: time, load average, CPU seconds and peak RSS of every step).
set -e
export OMP_NUM_THREADS=1
PY="python -m qmsr_oracle.cli"
D=${D:-/work/data/variants/cd}
O=${O:-/work/data/i11}
step() { echo "== $(date -u +%T) load $(cut -d' ' -f1-3 /proc/loadavg): $*"; /usr/bin/time -f "   %e s wall, %U s user, %S s sys, %M KB peak RSS" "$@"; }
# step $PY synth --preset medium --seed 0 --split-mode category-disjoint --out $D/medium-cd-seed0.h5 --quiet
step $PY reduce --cache $D/medium-cd-seed0.h5 --out $D/medium-cd-seed0.stats.h5 --quiet
step $PY solve --cache $D/medium-cd-seed0.stats.h5 --space single --split train --out $O/targets-cd-train.h5 --quiet
step $PY train --cache $D/medium-cd-seed0.h5 --targets $O/targets-cd-train.h5 --out $O/router-cd-mask --category-disjoint
step $PY evaluate --cache $D/medium-cd-seed0.h5 --router $O/router-cd-mask --by-category-split --json --quiet > $O/eval-cd-mask.json
step $PY evaluate --cache $D/medium-cd-seed0.h5 --router $O/router-cd-mask --by-category-split --quiet > $O/eval-cd-mask.txt
python reports/table2-small-cd/paired.py $D/medium-cd-seed0.h5 $O/router-cd-mask > $O/paired-cd-mask.json
