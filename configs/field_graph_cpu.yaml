# The field-graph pipeline at the quick sizes with phases long enough to learn on 2 cores.
# Measured 2026-12-22 (benchmarks/results/field_graph_cpu_preset.json; staged on one core beside the
# end-to-end run on the other: 36:41, end-to-end 48:38 for the same 17,500 steps). Held-out scenes
# hold 2-3 objects with stack_prob 0.7 (27.5 % of objects stacked), so "all on the table" is not
# near 100 %. Staged: phase 1 pose error 23.3 -> 2.62 cm, contact F1 0 -> 0.85; phase 2 retrieval
# 0.95 (chance 1/64), hard negatives 0.97 (chance 0.5); phase 3a text retrieval 0.31 (chance 1/64);
# phase 3b reach success 0.03 (untrained 0.0), reach distance 16 cm; queries from predicted
# beliefs: support chain 0.85 (baseline 0.725), what-if 0.725 (baseline 0.725: not above it; the
# top objects of stacks are missed). Phase 1 first waits for the slots to split the objects
# (slot_init_scale below; docs/field_graph/pipeline.md). configs/field_graph_quick.yaml is the
# 2-minute smoke version of the same sizes; configs/field_graph.yaml the seed's sizes for a GPU.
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
  slot_init_scale: 1.0
  edge_hidden: 16
  edge_dim: 8
encoder_loss: {sdf_points: 32}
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
# query accuracy (mjxlab eval): 16 scenes with the what-if query (it compiles the MJX settle)
eval: {scenes: 64, query_scenes: 16, query_what_if: true}
