# TOIL: train on `n_train` tasks, evaluate on `n_test` held-out tasks.
# Every group below is a plug-point; `python scripts/train.py learner=rf` swaps one.
defaults:
  - domain: airplane
  - setting: observable
  - algo: toil
  - learner: ${domain}     # each domain's own: conf/learner/<domain>.yaml names it (airplane, quadrotor: tvlqr; manip: rf)
  - detector: mmd
  - oracle: ${domain}      # each domain's default: conf/oracle/<domain>.yaml (airplane: casadi, manip: cma)
  - parallel: serial     # where oracle calls run: serial | processes | ray
  - log: none           # log=rerun writes RUN_DIR/rollouts.rrd (toil/recording.py)
  - _self_
  - optional tuned: ${domain}_${setting}   # the best configuration measured on development instances for this domain and setting (conf/tuned/; none: the values above)
  - optional tuned/algo@algo: ${algo}_${domain}_${setting}   # ... and its algorithm's own keys (conf/tuned/algo/<algo>_<domain>_<setting>.yaml), so a baseline gets none of TOIL's
  - experiment: null   # e.g. experiment=paper (files in conf/experiment/)
  - instances: dev     # dev: choose on test_seed below; final: report (docs/protocol.md)

seed: 0            # training tasks and everything random in training
test_seed: 1       # the held-out test tasks have a seed of their own (same for every algo); 1 = development
n_train: 30        # training tasks (oracle calls from x0)
n_test: 50
n_val: 30          # validation tasks for choosing the bandwidth (rollouts only, no oracle calls)
max_steps: 40      # rollout step budget H (room for mid-rollout replans)
save_generator: true
resume: null       # resume=DIR continues an interrupted run (scripts/train.py)
reuse_oracle_from: []   # run dirs whose oracle answers to identical questions are reused (time charged): ablations
inject_oracle_failures: 0   # k > 0: every k-th oracle call raises (fault-injection testing)
train_disturbance_level: 0.0   # > 0: training and validation tasks meet run-time disturbances at this level too (domain.disturbance, docs/robustness.md)
benchmark_algos: [trajopt, toil, dagger, supervised, nearest]   # scripts/benchmark.py runs these
budget_grid: [1, 2, 5, 10, 20, 40]   # scripts/budget.py: the n_train values (training budgets) it runs every algorithm at
budget_algos: [toil, toil_no_coverage, nearest, supervised, dagger]   # scripts/budget.py's rows (toil_no_coverage: algo.max_passes=0)
budget_dagger_max_n_train: null   # scripts/budget.py: DAgger only up to this n_train (its labels are oracle calls); null: the whole grid
ablation_rows: [toil, no_feedback, no_coverage, paper_selection, median_bandwidth, learner_tvlqr, learner_rf, learner_mlp, detector_knn, detector_ensemble, nearest]   # scripts/ablation.py (rows equal to toil on a domain are skipped)

hydra:
  run:
    dir: outputs/${hydra.runtime.choices.domain}-${setting.name}-${algo.name}-${learner.name}/${now:%Y-%m-%d_%H-%M-%S}   # domain, setting, algo, learner
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
