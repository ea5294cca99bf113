"""The NAVSIM bridge: files that NAVSIM users submit and read, without navsim or nuplan-devkit installed.

* :mod:`r2se.navsim.pickles`: a restricted unpickler that reads NAVSIM's pickles (it maps the classes
  it allows to plain stand-ins and refuses every other class: loading runs no code), and a writer
  that produces pickles NAVSIM's own code loads.
* :mod:`r2se.navsim.submission`: the leaderboard submission pickle and the per-token CSV that
  navsim's ``run_pdm_score`` writes.
"""
