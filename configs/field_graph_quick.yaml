# The three-model field-graph pipeline (seed 000, Section 7), CPU-sized: 64x64 images, up to 3
# objects and 4 slots, widths of 8-32, a few dozen steps per phase, 64 held-out scenes. Labels come
# from the scene generator's support tree (scenes.labels: generator) because the MJX settle
# compiles for ~80 s on 2 cores; configs/field_graph.yaml settles every scene in MJX. It shows the
# whole pipeline (phases 1, 2, 3a, 3b, checkpoints, resume, metrics, plots), not the seed's numbers.
task: field_graph
schedule: staged
scenes: {max_objects: 3, image_size: 64, labels: generator}
encoder:
  image_size: 64
  n_slots: 4
  slot_dim: 32
  latent_dim: 16
  attention_dim: 16
  backbone_features: [8, 16, 16, 32]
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
  phase1: {steps: 60, lr: 1.0e-3, log_every: 20, checkpoint_every: 30}
  phase2: {steps: 40, lr: 3.0e-3, log_every: 20, checkpoint_every: 20}
  phase3a: {steps: 40, lr: 3.0e-3, log_every: 20, checkpoint_every: 20}
  phase3b: {steps: 40, lr: 3.0e-3, log_every: 20, checkpoint_every: 20}
end_to_end: {warmup_lr: 3.0e-4, lr: 3.0e-3, refine_lr: 1.0e-3, log_every: 20, checkpoint_every: 50}
# query accuracy (mjxlab eval): 4 scenes, no what-if (it compiles the MJX settle); full: 64 with it
eval: {scenes: 64, query_scenes: 4, query_what_if: false}
