"""Figures shared by the training logs and the report (numpy + matplotlib only: the report
must work without torch)."""

from __future__ import annotations

import numpy as np


def confusion_figure(
    cm: np.ndarray,
    class_names: list[str],
    title: str = "",
    show: str = "counts",
    undecided: np.ndarray | None = None,
):
    """A confusion matrix (rows = true class) annotated with counts or fractions, each row
    normalised over all the class's samples. ``undecided``: the samples of each true class
    that a strategy left undecided (a hard vote's ties), drawn as a last column; with it the
    diagonal is the class's accuracy, an undecided sample counting as wrong."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    cm = np.asarray(cm, dtype=float)
    columns = list(class_names)
    if undecided is not None:
        cm = np.column_stack([cm, np.asarray(undecided, dtype=float)])
        columns.append("undecided")
    rows = cm / np.maximum(cm.sum(1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(6.5 + 0.6 * (undecided is not None), 5.5))
    ax.imshow(rows, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(len(columns)), columns, rotation=45, ha="right")
    ax.set_yticks(range(len(class_names)), class_names)
    for i in range(cm.shape[0]):
        for j in range(cm.shape[1]):
            text = f"{int(cm[i, j])}" if show == "counts" else f"{rows[i, j]:.2f}"
            ax.text(
                j,
                i,
                text,
                ha="center",
                va="center",
                fontsize=7,
                color="white" if rows[i, j] > 0.5 else "black",
            )
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig
