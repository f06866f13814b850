#!/usr/bin/env bash
# GPU call 2: tabletop likelihood table (MJX vs CPU mujoco.rollout) and labelled-scene throughput,
# then ours vs brax PPO on the lane env, same network and budget. Outputs go to $OUT.
set -u
. benchmarks/gpu_setup.sh || exit 1
export JAX_COMPILATION_CACHE_DIR=$PWD/.jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=2 MJXLAB_RESULTS=$OUT
log() { grep -v -i warp | tee -a $OUT/log2.txt; }
timeout ${TABLE_S:-120} python3 benchmarks/tabletop/likelihood_table.py --grids 36 256 --cpu-sims 4000 2>&1 | log
timeout ${SCENE_S:-150} python3 benchmarks/tabletop/scene_throughput.py --batch 4096 2>&1 | log
timeout ${BRAX_S:-330} mjxlab bench lane_brax configs/lane_keeping.yaml ppo.total_env_steps=${BRAX_STEPS:-4000000} \
  loop.progress_bar=false eval.seeds=1 export.on_finish=false --out $OUT/lane_brax.json 2>&1 | log
ls -la $OUT
