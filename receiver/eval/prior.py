"""Ours with its installation prior matched to the simulated lamps, and mismatched (beyond the paper).

Our solver is told how far the lamps may be from the database (receiver.pose.InstallationPrior:
survey sd 3 mm, tilt sd 0.5 deg per component by default), and by default that is exactly the
distribution the simulator draws installations from; a real user's prior is a guess.  Here the
simulator tilts the lamps more, or less, than by default (uniform over a cap of twice the stated
per-component sd) and ours runs on the very same frames twice: told the true tilt sd (matched)
and told a wrong one (mismatched: four times too small, or four times too large).  The survey
prior (3 mm) stays matched.  Frames: the static grid, one orientation per point, one phone per
installation, several installations (receiver.eval.installations).
"""
from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

from . import common as C
from . import installations as I
from . import static

NAME = "prior"
# (simulated tilt sd deg, ((variant, our tilt sd deg), ...)): the first variant is matched.
SETTINGS = ((1.0, (("ours@1", 1.0), ("ours@0.25", 0.25))),
            (0.25, (("ours@0.25", 0.25), ("ours@1", 1.0))))


def setting_key(tilt_sd_deg: float) -> str:
    return f"tilt_sd_{tilt_sd_deg:g}"


def run(out: Path, *, quick: bool = False, workers: int = 2, seed: int = 0,
        installations: int = I.DEFAULT_INSTALLATIONS) -> dict:
    out = C.output_dir(out)
    seeds = I.installation_seeds(seed, installations)
    base = C.Realism()
    t0 = time.monotonic()
    results = {}
    for sim_sd, priors in SETTINGS:
        realism = replace(base, lamp_tilt_max_deg=I.tilt_max_for_sd(sim_sd))
        variants = tuple(v for v, _ in priors)
        runs = static.run_installations(f"{NAME}: sim tilt sd {sim_sd}°", seeds, variants, quick, workers, 1,
                                        realism=realism,
                                        installation_priors={v: (base.db_sigma_m, sd) for v, sd in priors},
                                        n_orient=1)
        for r in runs:
            for rec in r["records"]:
                rec["tags"]["sim_tilt_sd_deg"] = sim_sd
        noise = static.with_bound(runs, quick, workers, variants[0])
        for r in runs:
            r["summaries"] = {v: static.summarise(r["records"], v) for v in variants}
            r["metrics"] = static.installation_metrics(r["summaries"], r["bound"])
        results[sim_sd] = {"runs": runs, "priors": priors, "noise": noise, "realism": realism,
                           "aggregate": I.aggregate([r["metrics"] for r in runs])}
    elapsed = time.monotonic() - t0
    frames = sum(len(r["records"]) for res in results.values() for r in res["runs"])
    first = results[SETTINGS[0][0]]["runs"][0]
    C.sample_figure(out / "sample.png", first["records"][0], "prior")

    sections, rows = [], []
    for sim_sd, res in results.items():
        agg = res["aggregate"]
        for k, (v, sd) in enumerate(res["priors"]):
            rows.append([f"{sim_sd}°", f"{sd}° ({'matched' if k == 0 else 'mismatched'})"]
                        + [I.fmt_spread(agg[f"{v}|{m}"], 2, 100) for m in ("mean_m", "max_m")]
                        + [I.fmt_spread(agg[f"{v}|failed_frames"], 0)])
        rows.append([f"{sim_sd}°", "efficient solver on the same installations (bound model)"]
                    + [I.fmt_spread(agg[f"bound|efficient_{m}_m"], 2, 100) for m in ("mean", "max")] + [""])
        table, per = static.installation_rows(res["runs"], agg, tuple(v for v, _ in res["priors"]))
        sections += [f"### Simulated tilt sd {sim_sd}° (uniform over a {I.tilt_max_for_sd(sim_sd):g}° cap)", "",
                     per, ""]
    params = {"installations": f"{installations} per setting (seeds {seeds[0]}-{seeds[-1]}, the same draws "
                               "scaled to each setting's tilt)",
              "frames": f"the static grid ({len(static.grid_points(quick))} points), one orientation per point "
                        "aimed at the lamps' midpoint, one frame, one phone per installation",
              "simulated tilt": "; ".join(f"sd {sd}° per component (uniform over a {I.tilt_max_for_sd(sd):g}° cap)"
                                          for sd, _ in SETTINGS),
              "our prior": "tilt sd as in the table, survey sd 3 mm (matched) in every run",
              "bound": "edge noise measured on the first installation of each setting"}
    scene = first["scene"]
    text = C.report_header("Ours with the installation prior matched and mismatched", NAME, seed, quick, params,
                           scene, frames, elapsed, installations)
    text += "\n".join(["## Results", "",
                       "Median and 10-90 % range over installations of each installation's grid mean and max "
                       "(3-D error of a point's mean position), ours told the true tilt sd (matched) or a wrong one, "
                       "on the very same frames:", "",
                       C.md_table(["simulated tilt sd", "ours told tilt sd", "mean 3-D per point (cm)",
                                   "max 3-D per point (cm)", "failed frames"], rows), "",
                       "What a wrong prior can do: too tight (told 0.25° when the lamps tilt by 1°), the solver "
                       "trusts the lamps' normals more than they deserve, and its consistency checks may refuse "
                       "frames; too loose (1° for 0.25°), it discounts what the normals say about f and the "
                       "vertical. The table says how much either costs here. The efficient solver is the bound "
                       "model's MAP told the true (simulated) distribution.", "",
                       "## Per installation", "", *sections])
    (out / "report.md").write_text(text)
    summary = {"experiment": NAME, "seed": seed, "quick": quick, "frames": frames, "elapsed_s": elapsed,
               "installations": installations, "seeds": seeds,
               "settings": {setting_key(sd): {"sim_tilt_sd_deg": sd,
                                              "priors": [{"variant": v, "tilt_sd_deg": p, "matched": k == 0}
                                                         for k, (v, p) in enumerate(res["priors"])],
                                              "edge_noise": res["noise"], "aggregate": res["aggregate"],
                                              "per_installation": [r["metrics"] | {"seed": r["seed"]}
                                                                   for r in res["runs"]]}
                            for sd, res in results.items()}}
    C.write_json(out / "summary.json", summary)
    C.write_json(out / "records.json", C.strip_records([x for res in results.values() for r in res["runs"]
                                                         for x in r["records"]]), indent=None)
    return summary
