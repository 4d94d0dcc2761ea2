"""The experiment's outputs: the printed table, the JSON document, and the paper's Figs. 2 and 3."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from errxfer.services.experiment.montecarlo import NEAREST, Result

LABELS = {
    "raw": "raw",
    "corrected": "corrected",
    NEAREST: "nearest ref",
    "kf_raw": "KF(raw)",
    "kf_corrected": "KF(corrected)",
}
COLOURS = {
    "raw": "tab:blue",
    "corrected": "tab:orange",
    NEAREST: "tab:purple",
    "leave_one_out": "tab:gray",
    "kf_raw": "tab:red",
    "kf_corrected": "tab:green",
}


def table(results: Sequence[Result]) -> str:
    """Position, range and bearing RMSE per ρ and estimator, one row per ρ; with several
    references, `nearest ref` beside `corrected`, and a block with each single reference's
    position RMSE, the leave-one-out RMSE beside the true one, and the fitted α."""
    estimators = results[0].estimators
    head = f"{'rho':>11} | " + " | ".join(f"{LABELS[e]:>13}" for e in estimators)
    rule = "-" * len(head)
    blocks = []
    for title, attr, fmt in (
        ("position RMSE, m", "rmse_position_m", "{:13.2f}"),
        ("range RMSE, m", "rmse_range_m", "{:13.2f}"),
        ("bearing RMSE, mrad", "rmse_bearing_rad", "{:13.4f}"),
    ):
        scale = 1e3 if attr == "rmse_bearing_rad" else 1.0
        rows = [title, head, rule]
        for r in results:
            values: dict[str, float] = getattr(r, attr)
            cells = " | ".join(fmt.format(values[e] * scale) for e in estimators)
            rows.append(f"{_rho_label(r):>11} | {cells}")
        blocks.append("\n".join(rows))
    if results[0].leave_one_out is not None:
        blocks.append(_references_block(results))
    return "\n\n".join(blocks)


def _references_block(results: Sequence[Result]) -> str:
    ids = list(results[0].single_rmse_position_m)
    cols = [*ids, "corrected", "LOO vs GPS", "LOO vs truth", "LOO NEES", "alpha 1/m r/b"]
    rows = ["several references: position RMSE, m, corrected from each reference alone, from all",
            "(targets, true); each reference corrected from the others (leave-one-out); fitted α",
            f"{'rho':>11} | " + " | ".join(f"{c:>12}" for c in cols)]  # fmt: skip
    rows.append("-" * len(rows[-1]))
    for r in results:
        loo, alpha = r.leave_one_out, r.alpha
        assert loo is not None
        assert alpha is not None
        cells = [r.single_rmse_position_m[i] for i in ids]
        cells += [r.rmse_position_m["corrected"], loo.rmse_position_m_vs_gps]
        cells += [loo.rmse_position_m_vs_truth, loo.nees]
        pairs = zip(alpha.alpha_per_m, alpha.sd_per_m, strict=True)
        fitted = " / ".join(f"{a:.3g}±{sd:.2g}" for a, sd in pairs)
        text = " | ".join(f"{c:12.2f}" for c in cells)
        rows.append(f"{_rho_label(r):>11} | {text} | {fitted}")
    return "\n".join(rows)


def _rho_label(r: Result) -> str:
    rho = r.rho
    if rho is None:
        return "exp(-αd)"
    if isinstance(rho, tuple):
        return f"{rho[0]:g}/{rho[1]:g}"
    return f"{rho:g}"


def document(
    results: Sequence[Result], runs: int, seed: int, rhos: Sequence[float] | None
) -> dict[str, object]:
    """The `--json` document: the scenario as resolved, the run count, seed and per-ρ figures."""
    scenario = results[0].scenario.model_dump(mode="json")
    if rhos is not None:
        scenario["correlation"]["rho"] = list(rhos)
    return {
        "scenario": scenario,
        "runs": runs,
        "seed": seed,
        "results": [r.to_json() for r in results],
    }


def plot(results: Sequence[Result], path: Path) -> None:
    """Fig. 2 (top row: raw vs corrected position RMSE over time, a panel per ρ) and Fig. 3 (bottom
    row: correction vs Kalman filtering, with correct-then-filter) in one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(results)
    fig, axes = plt.subplots(2, n, figsize=(4.2 * n, 7.5), sharex=True, squeeze=False)
    rows = (("raw", "corrected"), ("corrected", "kf_raw", "kf_corrected"))
    titles = ("Fig. 2: error transfer and correction", "Fig. 3: correction vs filtering")
    for j, r in enumerate(results):
        for i, names in enumerate(rows):
            ax = axes[i][j]
            for name in names:
                ax.plot(r.t_s, r.per_step[name], label=LABELS[name], color=COLOURS[name], lw=1.2)
            if i == 0 and r.leave_one_out is not None:
                ax.plot(r.t_s, r.per_step[NEAREST], label=LABELS[NEAREST], color=COLOURS[NEAREST])
                ax.plot(r.t_s, r.leave_one_out.per_step, label="leave-one-out (truth-free)",
                        color=COLOURS["leave_one_out"], ls="--", lw=1.0)  # fmt: skip
            ax.set_title(f"ρ = {_rho_label(r)}")
            ax.set_ylim(bottom=0)
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_ylabel(f"{titles[i]}\nposition RMSE of targets 2.., m", fontsize=9)
            if i == 1:
                ax.set_xlabel("time, s")
            ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
