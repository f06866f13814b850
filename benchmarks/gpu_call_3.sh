#!/usr/bin/env bash
# GPU call 3: field-graph throughput per phase at the seed's sizes (a few hundred steps of each
# phase of configs/field_graph.yaml; steps/s are in metrics.jsonl as <phase>/steps_per_s), then
# Experiment D at the seed's field size. Outputs go to $OUT.
set -u
. benchmarks/gpu_setup.sh || exit 1
export JAX_COMPILATION_CACHE_DIR=$PWD/.jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=2 MJXLAB_RESULTS=$OUT
log() { grep -v -i warp | tee -a $OUT/log3.txt; }
S=${FG_STEPS:-300}
timeout ${FG_S:-360} mjxlab train configs/field_graph.yaml train.phase1.steps=$S train.phase2.steps=$S \
  train.phase3a.steps=$S train.phase3b.steps=$S train.phase1.eval_every=0 train.phase2.eval_every=0 \
  train.phase3a.eval_every=0 train.phase3b.eval_every=0 eval.scenes=64 --runs /tmp/fg 2>&1 | log
r=$(ls -d /tmp/fg/* 2>/dev/null | head -1)
[ -n "$r" ] && tar czf $OUT/field_graph_run.tgz --exclude=checkpoints -C /tmp/fg .
timeout ${NF_S:-200} mjxlab experiment neural_field configs/field_graph/neural_field.yaml --results $OUT/neural_field 2>&1 | log
ls -la $OUT
