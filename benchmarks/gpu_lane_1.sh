#!/usr/bin/env bash
# GPU call 1: env throughput (1k/4k/16k), PPO throughput (1 seed), and a short full-config training
# stopped by SIGINT (the loop checkpoints on it). Every step has its own time limit; outputs go to $OUT.
set -u
. benchmarks/gpu_setup.sh || exit 1
export JAX_COMPILATION_CACHE_DIR=$PWD/.jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=2
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
log() { grep -v -i warp | tee -a $OUT/log.txt; }
timeout 200 mjxlab bench lane_env --envs 1024,4096,16384 --out $OUT/lane_env.json 2>&1 | log
timeout 110 mjxlab bench lane_ppo configs/lane_keeping.yaml --chunks 1 --out $OUT/lane_ppo_1seed.json 2>&1 | log
timeout -s INT ${TRAIN_S:-230} mjxlab train configs/lane_keeping.yaml ppo.total_env_steps=${TRAIN_STEPS:-12000000} \
  loop.eval_every_chunks=3 loop.progress_bar=false eval.seeds=1 --runs /tmp/runs 2>&1 | log
r=$(ls -d /tmp/runs/* 2>/dev/null | head -1)
[ -n "$r" ] && cp $r/metrics.jsonl $OUT/train_metrics.jsonl && cp $r/plots/learning_curves.png $OUT/ 2>/dev/null
tar czf $OUT/jaxcache.tgz .jaxcache 2>/dev/null; ls -la $OUT
