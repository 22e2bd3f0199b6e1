# Algorithm 1 with its coverage loop.
name: toil
_target_: toil.algorithms.toil.run   # its entry point, run(ctx) -> (test rollouts, metrics, generator or None)
max_passes: 5       # passes over the training tasks; a warning when hit (the paper's loop and batched; adaptive: its budget bounds them)
coverage: sequential   # sequential: the paper's loop; batched: first uncovered state of every task per pass, solved concurrently; adaptive: toil/coverage.py
# coverage=adaptive: also roll out fresh tasks each pass, repair where rollouts fail, stop when a
# one-sided Clopper-Pearson lower bound on success over never-seen fresh tasks reaches the target
target_success: 0.95   # the bound to certify (strictly between 0 and 1)
confidence: 0.95       # the certificate's overall level (certificate k at 1 - (1 - confidence) / 2^k)
max_oracle_calls: 100  # all oracle calls, the initial ones included (>= n_train)
fresh_per_pass: 20     # fresh exploration tasks per pass, stream [seed, 5, pass]
n_certify: null        # certification tasks (stream [seed, 6, k]); null: planned from the latest fresh rollouts (toil/coverage.py certify_size)
max_certify: 400       # the most tasks a planned certificate rolls out (rollouts only, no oracle call)
call_from: first_uncovered   # a failing rollout is repaired from: x0 | first_uncovered (x0 if none) | before_failure (3 steps before it ended)
call_uncovered: false  # also call from the first uncovered state of a rollout that succeeds
# phase 4, start rating (toil/start_rating.py; needs a sticky selection rule, and for level > 0 a
# domain with run-time disturbances): which whole plan an episode starts on, by measured success
start_rating:
  tasks: 0        # fresh rating tasks (stream [seed, 12], disturbances [seed, 13, task]), each flown once per plan; 0: no phase 4
  level: 0.0      # the domain.disturbance level of those rollouts (0: the hidden parameter only)
  neighbours: 20  # the rating tasks nearest an episode's condition that estimate each plan's success
  commit: true    # the episode flies its started plan to the last knot before the rule picks again (false: the rule from step 1)
# phase 5, recovery plans (toil/recovery.py; needs a domain with run-time disturbances and
# RestartRegistration, and a selection rule with progress): where a kept plan runs out short of the goal
recovery:
  draws: 0        # disturbed rollouts of each training task (stream [seed, 11, draw, task]); 0: no phase 4
  level: 1.0      # the domain.disturbance level of those rollouts
  max_calls: 50   # recovery oracle calls at most
