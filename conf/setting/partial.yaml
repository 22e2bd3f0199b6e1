# Partially observable (paper section 4): the policy sees an observation o, never alpha
# nor P(alpha | o). Each task draws o, then n_samples alphas from the domain's posterior;
# the robust oracle (Eqn. 3) plans one control sequence for all of them, and the task is
# simulated with one of them (airplane: o = mass, alpha = control gain, see docs/airplane.md).
name: partial
n_samples: 5    # M posterior samples per task (>= 1)
