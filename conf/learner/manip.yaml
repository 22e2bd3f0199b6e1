# The hand's learner (config.yaml picks conf/learner/<domain>.yaml): random-forest feed-forward
# plus TVLQR correction, the learner every measurement of the hand used (docs/manip.md).
defaults:
  - rf
  - _self_
