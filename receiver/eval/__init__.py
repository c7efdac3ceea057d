"""Experiments of the paper's Section IV, re-run on simulated frames with both solvers.

One module per experiment, each with ``run(out_dir, *, quick, workers, seed) -> summary dict``
(and ``installations`` for those in MULTI_INSTALLATION, receiver.eval.installations);
``common`` holds the shared scene, runner and statistics; ``summary`` writes the headline
table of a reports directory.  Entry point: ``vlp eval EXPERIMENT --out reports/EXPERIMENT/``.
May import every receiver module but cli.
"""

# "bound" last: it compares its Cramér–Rao bound with the numbers the others measured.
EXPERIMENTS = ("static", "posture", "focal", "decode", "dynamic", "latency", "calibrated", "third_lamp", "prior",
               "track", "luminaire", "bound")
# Those that run on several installations (`--installations N`, receiver.eval.installations).
MULTI_INSTALLATION = ("static", "posture", "focal", "prior", "calibrated", "third_lamp", "dynamic")
