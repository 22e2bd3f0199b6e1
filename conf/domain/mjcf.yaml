# Any MuJoCo model as a domain (docs/mjcf.md): the task file conf/task/<name>.yaml names the
# model, the goal, the failures, the horizon, the distribution and the uncertain fields.
# python scripts/train.py domain=mjcf task=cartpole_swingup
defaults:
  - /task@_global_.task: cartpole_swingup
  - _self_
_target_: domains.mjcf.domain.MjcfDomain
task: ${task}
task_dir: null            # where a task's relative model path is looked up first (null: conf/task/)
feedback_eps: 1.0e-6      # mjd_transitionFD's finite-difference step for the feedback law
