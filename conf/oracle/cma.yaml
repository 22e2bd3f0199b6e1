# The hand (domain=manip): CMA-ES (`cma` package) over push and lift parameterizations, every
# candidate executed in MuJoCo (batched mujoco.rollout on domain.n_threads threads).
# See docs/manip.md. Only plans re-judged as succeeding under every centre of mass are returned.
_target_: domains.manip.oracle.ManipCMAOracle
families: [push, lift]      # searched in this order
stop_at_first_success: true # true: a verified push ends the solve (a lift costs ~10x more effort)
popsize: 10                 # CMA-ES population per generation
max_generations: 8
min_generations: 2          # stop after this many once a successful candidate exists
give_up_generations: 4      # a family with no successful candidate after this many is abandoned
sigma0: 0.15                # initial step size; parameters are normalized to [0, 1]
robust_samples: 6           # partial setting: optimize over at least this many COMs (task's + fresh draws from P(alpha | o))
finger_torque_weight: 0.1   # effort = sum |W dq|^2 / dt + this * integral(finger torque^2)
failure_penalty: 20.0       # added per failed sample, plus shaped terms (distance, tilt, penetration, force)
margin_weight: 0.5          # small push towards plans with slack in every tolerance
seed: 0
