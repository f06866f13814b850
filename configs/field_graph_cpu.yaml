# The field-graph pipeline at the quick sizes with phases long enough to learn on 2 cores.
# Measured 2026-12-24 (benchmarks/results/field_graph_cpu_preset.json; three seeds, each on one core
# beside another run: 39:24, 38:56, 33:52). Held-out scenes hold 2-3 objects with stack_prob 0.7
# (a fifth of the objects stacked), so "all on the table" is not near 100 %. Staged, seeds 0 / 1 / 2:
# phase 1 pose error 2.95 / 2.84 / 2.79 cm, contact F1 0.83 / 0.80 / 0.83; phase 2 retrieval
# 0.94-0.97 (chance 1/64), hard negatives 0.97-0.98 (chance 0.5); phase 3a text retrieval 0.17-0.27
# (chance 1/64); phase 3b reach success 0.05 / 0.08 / 0.02 (untrained 0.0 / 0.03 / 0.0: barely
# above); queries from predicted beliefs on 64 scenes: support chain 0.93-0.94 and what-if
# 0.87-0.92 (both baselines 0.80).
# An 8x8 feature grid (last stride 1) gives a stack's two objects cells of their own; matching
# on the slots' attention masks too (mask_match_weight) splits the slots from the first steps
# (docs/field_graph/pipeline.md). configs/field_graph_quick.yaml is the 2-minute smoke version of
# the same sizes; configs/field_graph.yaml the seed's sizes for a GPU.
task: field_graph
schedule: staged
scenes: {min_objects: 2, max_objects: 3, image_size: 64, labels: generator, stack_prob: 0.7}
encoder:
  image_size: 64
  n_slots: 4
  slot_dim: 32
  latent_dim: 16
  attention_dim: 16
  backbone_features: [8, 16, 16, 32]
  backbone_strides: [2, 2, 2, 1]
  slot_init_scale: 1.0
  edge_hidden: 16
  edge_dim: 8
encoder_loss: {sdf_points: 32, mask_match_weight: 5.0}
field: {width: 32, depth: 2, pos_frequencies: 3, dir_frequencies: 1, time_frequencies: 0, num_classes: 2}
vectorizer: {hidden: 32, output_dim: 32, attention_dim: 16}
cross:
  embed_dim: 32
  text_dim: 32
  text_heads: 2
  text_layers: 1
  text_ff: 64
  image_features: [8, 16, 16]
  fuse_heads: 2
  action_hidden: [32, 16]
reach: {horizon: 10, max_step: 0.06}
train:
  batch_size: 16
  time_limit_s: 2700
  phase1: {steps: 14000, lr: 1.0e-3, lr_schedule: cosine, decay_from: 0.6, log_every: 100, eval_every: 2000, checkpoint_every: 500}
  phase2: {steps: 1500, lr: 3.0e-3, log_every: 100, eval_every: 500, checkpoint_every: 500}
  phase3a: {steps: 1000, lr: 3.0e-3, log_every: 100, eval_every: 500, checkpoint_every: 500}
  phase3b: {steps: 1000, lr: 3.0e-3, log_every: 100, eval_every: 500, checkpoint_every: 500}
end_to_end: {warmup_lr: 3.0e-4, lr: 3.0e-3, refine_lr: 1.0e-3, log_every: 20, checkpoint_every: 50}
# query accuracy (mjxlab eval): 64 scenes with the what-if query (1-2.5 min on one core; it compiles the MJX settle)
eval: {scenes: 64, query_scenes: 64, query_what_if: true}
