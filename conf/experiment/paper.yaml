# @package _global_
# The paper's recipe, faithfully: bootstrap forests, median-heuristic bandwidth.
defaults:
  - override /learner: rf_paper
detector:
  bandwidth: median
