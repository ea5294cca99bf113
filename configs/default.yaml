# The defaults of r2se run on the embedded default preset, written out (every field is optional).
preset: default
pretrain:
  vocab_size: 256
  epochs: 16
  batch_size: 64
  lr: 0.002
  sigma: 0.5
  model: {d_model: 64, n_heads: 4, d_ffn: 128, n_decoder_layers: 3, selection: hydra}
mine: {beta_per: 0.1, beta_ent: 0.01, eps_percent: 10.0, min_ceiling: 0.8, clip_halfwidth: 2, n_normal_clips: 2, retrieval: same_log}
refine:
  objective: dense
  rl_temperature: 0.25
  epochs: 12
  lr: 0.02
  lam: 0.5
  alpha_pretrain: 2.0
  imitation_on_hard: false
  imitation_min_pdms: 0.8
  beta: 1.0
  beta_on_hard: false
  w_subscore: 0.0
  adapters: {k: 6, rank: 16}
gate: {tail: gpd, specialist_when: cdf_above, fit_on: val, choose_sigma: true, forget_budget: 0.02,
       doubt_grid: [0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5],
       margin_grid: [0.0025, 0.005, 0.01, 0.015, 0.02, 0.03, 0.04, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1, 1.5, 2]}
# the second specialist (the whole planner fine-tuned with the RL objective, behind its margin) and the pick
# between it and ID0 on data/default-heldout (built on demand); docs/refinement.md
finetune: {enabled: true, lr: 5.0e-5, pick_on: heldout}
