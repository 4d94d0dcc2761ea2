"""The experiment's outputs: the printed table, the JSON document, and the paper's Figs. 2 and 3."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from errxfer.services.core.metrics import ESTIMATORS
from errxfer.services.experiment.montecarlo import Result

LABELS = {
    "raw": "raw",
    "corrected": "corrected",
    "kf_raw": "KF(raw)",
    "kf_corrected": "KF(corrected)",
}
COLOURS = {
    "raw": "tab:blue",
    "corrected": "tab:orange",
    "kf_raw": "tab:red",
    "kf_corrected": "tab:green",
}


def table(results: Sequence[Result]) -> str:
    """Position, range and bearing RMSE per ρ and estimator, one row per ρ."""
    head = f"{'rho':>11} | " + " | ".join(f"{LABELS[e]:>13}" for e in ESTIMATORS)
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
            cells = " | ".join(fmt.format(values[e] * scale) for e in ESTIMATORS)
            rows.append(f"{_rho_label(r):>11} | {cells}")
        blocks.append("\n".join(rows))
    return "\n\n".join(blocks)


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
