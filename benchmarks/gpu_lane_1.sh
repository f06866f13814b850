#!/usr/bin/env bash
# GPU call 1: env throughput (1k/4k/16k), PPO throughput (1 seed), a full-config training under a
# wall-clock limit (loop.time_limit_s: stops as at the end, with final eval and plots), and its
# eval on the other track. Every step has its own time limit; outputs go to $OUT.
set -u
. benchmarks/gpu_setup.sh || exit 1
export JAX_COMPILATION_CACHE_DIR=$PWD/.jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=2
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
log() { grep -v -i warp | tee -a $OUT/log.txt; }
timeout ${ENV_S:-160} mjxlab bench lane_env --envs 1024,4096,16384 --out $OUT/lane_env.json 2>&1 | log
timeout ${PPO_S:-80} mjxlab bench lane_ppo configs/lane_keeping.yaml --chunks 1 --out $OUT/lane_ppo_1seed.json 2>&1 | log
timeout -s INT $(( ${TRAIN_S:-140} + 120 )) mjxlab train configs/lane_keeping.yaml loop.time_limit_s=${TRAIN_S:-140} \
  loop.eval_every_chunks=2 loop.progress_bar=false export.on_finish=false --runs /tmp/runs 2>&1 | log
r=$(ls -d /tmp/runs/* 2>/dev/null | head -1)
if [ -n "$r" ]; then
  timeout 60 mjxlab eval $r --track tasks/lane_keeping/tracks/carolo_alt.json --no-video 2>&1 | log
  tar czf $OUT/run.tgz --exclude=checkpoints -C /tmp/runs .
fi
tar czf /tmp/jaxcache.tgz .jaxcache 2>/dev/null && [ $(stat -c %s /tmp/jaxcache.tgz) -lt 16000000 ] && cp /tmp/jaxcache.tgz $OUT/
ls -la $OUT
