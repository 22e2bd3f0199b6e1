# A rerun recording of the run, written after evaluation (toil/recording.py): every test
# rollout on a per-step timeline (selected controller, MMD scores and thresholds, state,
# control, duration), the 2D scene (airplane) or the 3D scene replayed in MuJoCo (hand),
# and every oracle call of training as an event.
# Open it with `rerun RUN_DIR/rollouts.rrd`. Needs `pip install -e ".[rerun]"`.
name: rerun
file: rollouts.rrd      # inside the run directory
spawn: false            # true: also stream to a viewer spawned on this machine
oracle_run: null        # a run dir of algo=trajopt with the same test tasks: its plans are shown beside TOIL's
fps: 25                 # a domain drawn in 3D (the hand): frames per simulated second of the replayed path
