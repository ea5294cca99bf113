# The large preset at navtrain scale: about 10^5 scenes and the paper's vocabulary of M = 8192.
# Meant for a cluster and GPUs (docs/scale.md), e.g.
#   r2se --engine ray --ray-address auto run --preset large --device cuda
# On 2 CPU cores the score cache alone is about 8 x 10^8 trajectories (more than a day).
preset: large
pretrain:
  vocab_size: 8192
  batch_size: 64
mine:
  eps_percent: 1.0  # the paper's 1 % of navtrain (about 1,000 cases)
