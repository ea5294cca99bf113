# Every stage on the smoke preset in under a minute on 2 CPU cores (CI's end-to-end test). The numbers
# are not meaningful: a 3-epoch model on 110 scenes (seed 1 even collapses to an off-road vocabulary entry).
preset: smoke
pretrain:
  vocab_size: 64
  epochs: 3
  batch_size: 32
  warmup_steps: 5
  model: {d_model: 32, d_ffn: 64, n_decoder_layers: 2, n_detection_queries: 8}
mine:
  eps_percent: 10
refine:
  epochs: 2
  batch_size: 16
  group_size: 8
  adapters: {k: 3, rank: 4}
