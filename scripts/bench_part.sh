#!/usr/bin/env bash
# One part of the headline benchmark (make bench-unpose): one data set, method and object, every N,
# both settings and every seed, single-threaded so JOBS parts share the cores without contention.
# usage: scripts/bench_part.sh lmo|syn METHOD OBJECT   (env: VENV SHARED SEEDS ESTIMATION PARTS)
set -euo pipefail
data=$1 method=$2 object=$3
venv=${VENV:-.venv} shared=${SHARED:-../shared/data} parts=${PARTS:-out/parts}
estimation=${ESTIMATION:-per-frame}
case $data in
  lmo) dataset=$shared/lmo_scene2 stride=6 ;;
  syn) dataset=out/syn_ycbv stride=3 ;;
  *) echo "bench_part.sh: data set must be lmo or syn, not '$data'" >&2; exit 2 ;;
esac
out=$parts/${data}_${method}_${estimation}_$object
mkdir -p "$out"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMBA_NUM_THREADS=1
# shellcheck disable=SC2086  # SEEDS is a list
"$venv/bin/unpose" bench --method "$method" --dataset "$dataset" --objects "$object" --views 1 8 16 \
    --settings known estimated --estimation "$estimation" --seeds ${SEEDS:-0 1 2} --test-stride "$stride" \
    --out "$out" > "$out/bench.log" 2>&1 || { echo "bench part $data $method $object failed: see $out/bench.log" >&2; exit 1; }
echo "bench part $data $method $object ($estimation) done"
