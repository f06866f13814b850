#!/usr/bin/env bash
# GPU call 4 (issue #7, point 2): our ACT (Flax) vs LeRobot's ACT (lerobot 0.6.1, PyTorch) at the
# seed's sizes (configs/act_arm.yaml: 480x640, ResNet-18, d 256, 4/4/1 layers, chunk 50, batch 8,
# lr 1e-5), same demos, same GPU, one call: demo generation (timed), ours, then the peer, each in
# its own process under its own `timeout`; then benchmarks/results-style JSON in $OUT.
# Needs .whl carried with lerobot, draccus, gymnasium, termcolor, mergedeep (besides the usual ones):
#   bash ../shared/tools/device-wheels.sh lerobot==0.6.1 draccus==0.11.6 gymnasium==1.4.0 termcolor==3.4.0 mergedeep==1.3.4
# (+2.3 MB; the rest of what lerobot.policies.act imports is in the GPU image: torch 2.11, torchvision 0.26, ...)
# Limits (env): STEPS optimiser steps per side, WARMUP untimed steps, WINDOW steps per rate window
# (the steady-state check), HOLDOUT held-out episodes, EPISODES demos to generate (50, the seed's),
# DEMO_BATCH episodes simulated at once (50), DEMO_REPEAT 2 for a compiled demo rate too,
# DEMO_S / OURS_S / PEER_S seconds per stage, NAME -> act_vs_lerobot_$NAME.json; MJXLAB_COMMIT
# names the commit (the GPU copy has no .git). Run: MJXLAB_COMMIT=<sha> bash benchmarks/gpu_call_4.sh
set -u
. benchmarks/gpu_setup.sh || exit 1
export JAX_COMPILATION_CACHE_DIR=$PWD/.jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=2 MJXLAB_RESULTS=$OUT
log() { grep -v -i warp | tee -a $OUT/log4.txt; }
python3 -c "import torch, torchvision, lerobot.policies.act.modeling_act as m; print('torch', torch.__version__, torchvision.__version__, torch.cuda.get_device_name(0))" 2>&1 | log
W=/tmp/avl
A="--config configs/act_arm.yaml --work $W --steps ${STEPS:-1000} --warmup ${WARMUP:-100} --window ${WINDOW:-100} --holdout ${HOLDOUT:-5} --name ${NAME:-seed_gpu}"
timeout ${DEMO_S:-170} python3 benchmarks/arm/act_vs_lerobot.py demos $A --demo-repeat ${DEMO_REPEAT:-1} \
  demos.num_episodes=${EPISODES:-50} demos.batch=${DEMO_BATCH:-50} 2>&1 | log
timeout ${OURS_S:-170} python3 benchmarks/arm/act_vs_lerobot.py ours $A 2>&1 | log
timeout ${PEER_S:-150} python3 benchmarks/arm/act_vs_lerobot.py peer $A 2>&1 | log
timeout 20 python3 benchmarks/arm/act_vs_lerobot.py combine $A 2>&1 | log
cp $W/*.json $OUT/ 2>/dev/null
ls -la $OUT
