"""The human-like inverse-model condition of ``motorsim reproduce`` (issue 14).

Beside the paper's potential field, every paper condition is filtered again
with a human-like inverse model (``reaching.build(..., inverse=...)``, default
``"second_order"``): the SMC recognizer with ``KLNovelty`` and the exact ideal
observer *of that model* (its Kalman bank, or its switch-time bank for switch
clips), on the same clips. Results sit in ``results.json`` under the key
``"<condition> (<inverse>)"``; the report gets one table of both models.
"""
from __future__ import annotations

from .sweep import PAPER_CONDITIONS, Task

METHODS = ("smc", "ideal")


def condition_key(condition: str, inverse: str) -> str:
    """The results key of a condition under an inverse model (the paper's keeps the plain name)."""
    return condition if inverse == "potential" else f"{condition} ({inverse})"


def plan(settings) -> list[Task]:
    """SMC and ideal-observer tasks of the four paper conditions under ``settings.inverse`` (none for ``None``)."""
    if settings.inverse in (None, "potential"):
        return []
    return [Task(name, method, 1 if method == "ideal" else settings.particles, settings.seed, settings.clips,
                 settings.thresholds, settings.hold, keep_posteriors=True, inverse=settings.inverse)
            for name in PAPER_CONDITIONS for method in METHODS]


def table(conditions: dict, inverse: str | None, threshold: float = 0.7) -> list[str]:
    """Accuracy, right-one-third-in and mean response (ms) of both inverse models per condition and method."""
    if inverse in (None, "potential"):
        return ["(no human-like condition in this run)"]
    key = f"{threshold:g}"
    lines = [f"| condition | method | potential: accuracy | right at 1/3 | response ms | {inverse}: accuracy | "
             "right at 1/3 | response ms |", "|---|---|---|---|---|---|---|---|"]
    for name in PAPER_CONDITIONS:
        for method in METHODS:
            cells = []
            for model in ("potential", inverse):
                record = conditions.get(condition_key(name, model), {}).get("methods", {}).get(method)
                if record is None:
                    cells += ["-", "-", "-"]
                    continue
                row = record["summary"][key]
                third = record.get("third_of_reach_correct")
                cells += [f"{row['accuracy']:.2f}", "-" if third is None else f"{third:.2f}",
                          f"{row['mean_response_ms']:.0f}"]
            lines.append(f"| {name} | {method} | " + " | ".join(cells) + " |")
    return lines


__all__ = ["METHODS", "condition_key", "plan", "table"]
