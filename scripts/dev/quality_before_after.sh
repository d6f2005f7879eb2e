#!/bin/bash
# Map quality of an older checkout against this one, every map scored by this checkout's evaluate:
# boundary F1 (tolerance 0 / 1) on the Stage cave, hospital_section and the paper's two recordings,
# and held-out scan prediction on intel. Run it in an empty folder holding cave.log, hosp.log
# (slam-ogm simulate --world .../stage/{cave,hospital_section}.png --seconds 120) and intel_train.log
# (intel with every 10th scan removed), e.g.
#   OLD_CHECKOUT=/tmp/old OLD_CLI=slam_ogm.cli bash scripts/dev/quality_before_after.sh

# the reference data where the package looks for it ($SLAM_OGM_DATA, data/, ../shared/data)
S=$(PYTHONPATH=$(cd "$(dirname "$0")/../.." && pwd) python -c "from slam_ogm.io.locate import data_root_or_default; print(data_root_or_default())")
OLD="env PYTHONPATH=${OLD_CHECKOUT:?set OLD_CHECKOUT to a checkout of the commit to compare with} python -m ${OLD_CLI:-slam_ogm}"
NEW="env PYTHONPATH=$(cd "$(dirname "$0")/../.." && pwd) python -m slam_ogm"
declare -A LOG=( [cave]=cave.log [hosp]=hosp.log [pcave]=$S/paper/cave/cave-paper.log.gz [phosp]=$S/paper/hospital_section/hospital_section-paper.log.gz )
declare -A TRUTH=( [cave]="$S/stage/cave.png --world-size 16 16" [hosp]="$S/stage/hospital_section.png --world-size 45.25 18.45" [pcave]="$S/stage/cave.png --world-size 16 16" [phosp]="$S/stage/hospital_section.png --world-size 45.25 18.45" )
declare -A RES=( [cave]=0.05 [hosp]=0.05 [pcave]=0.144144 [phosp]=0.144144 )
for ds in cave hosp pcave phosp; do
  for v in "old ism pcsm" "old bp-max pcsm" "old srmp pcsm" "new ism beam" "new bp-max beam" "new srmp beam" "new bp-max pcsm" "new srmp pcsm"; do
    set -- $v; out=${ds}_$1_$2_$3
    if [ $1 = old ]; then $OLD map ${LOG[$ds]} --method $2 --model $3 --seconds 8 --resolution ${RES[$ds]} --out $out >/dev/null 2>&1
    else $NEW map ${LOG[$ds]} --method $2 --model $3 --seconds 8 --resolution ${RES[$ds]} --out $out >/dev/null 2>&1; fi
    echo "$ds $1 $2 $3: $($NEW evaluate $out.yaml --log ${LOG[$ds]} --truth ${TRUTH[$ds]} 2>&1 | tail -1 | grep -o 'f1_tol[01]=[0-9.]*' | tr '\n' ' ')"
  done
done
L=$S/radish/intel-corrected.log.gz
for v in "old ism pcsm" "old bp-max pcsm" "old srmp pcsm"; do
  set -- $v; out=intel_$1_$2_$3
  $OLD map intel_train.log --poses log --laser-offset 0 --method $2 --model $3 --seconds 10 --out $out >/dev/null 2>&1
  echo "intel $1 $2 $3: $($NEW evaluate $out.yaml --log $L --hold-out 10 2>&1 | tail -1 | grep -o 'within[12]=[0-9.]*' | tr '\n' ' ')"
done
for v in "new ism beam" "new bp-max beam" "new srmp beam" "new bp-max pcsm" "new srmp pcsm"; do
  set -- $v; out=intel_$1_$2_$3
  $NEW map $L --poses log --hold-out 10 --method $2 --model $3 --seconds 10 --out $out >/dev/null 2>&1
  echo "intel $1 $2 $3: $($NEW evaluate $out.yaml --log $L 2>&1 | tail -1 | grep -o 'within[12]=[0-9.]*' | tr '\n' ' ')"
done
