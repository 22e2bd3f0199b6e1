# Reinforcement learning baseline: a Stable-Baselines3 agent trained on this domain's toil.envs
# environment (docs/interop.md), scored by TOIL's own rollouts on the same test instances as
# every other row. Needs the interop extra (pip install -e '.[interop]'). No oracle call.
name: sb3
_target_: toil.algorithms.sb3.run   # its entry point, run(ctx) -> (test rollouts, metrics, generator or None)
agent: PPO                # a stable_baselines3 algorithm class by name: PPO, SAC, TD3, A2C, DDPG
total_timesteps: 1000000  # environment steps at most ...
max_wall_s: 1800          # ... or this many seconds of training ...
max_cpu_s: null           # ... or this many seconds of the process's CPU time (null: none), whichever comes first
n_envs: 1                 # environments stepped together (rl-zoo's default for the MuJoCo tasks)
curve_every: 10000        # environment steps between training-curve points (RUN_DIR/training_curve.json) and checkpoints
torch_threads: 1          # torch CPU threads of the agent
# Hyper-parameters: rl-baselines3-zoo's published MuJoCo defaults (hyperparams/ppo.yml and
# sac.yml, the `mujoco-defaults` anchors: SB3's own defaults, PPO with normalize: true, SAC with
# learning_starts: 10000); an agent not listed gets SB3's own defaults. `normalize` is rl-zoo's
# key (VecNormalize of observations and rewards while training; frozen, observations only, when
# evaluated); every other key goes to the agent's constructor. Override one with
# +algo.hyperparameters.KEY=VALUE (over the preset).
presets:
  PPO: {normalize: true}
  SAC: {normalize: false, learning_starts: 10000}
hyperparameters: {}
