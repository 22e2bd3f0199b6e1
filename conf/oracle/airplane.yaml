# The airplane's default oracle (config.yaml picks conf/oracle/<domain>.yaml): CasADi/IPOPT.
defaults:
  - casadi
  - _self_
