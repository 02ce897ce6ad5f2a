"""The picture of annotations/README.md: a rendered larva with its 22 keypoints numbered and
named, the head and tail marked and the clockwise order shown (`dlpose annotate picture`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.common.skeleton import HEAD, KEYPOINT_NAMES, N_KEYPOINTS, TAIL, contour_from_centerline
from stages.simulation.body import make_body_plan
from stages.simulation.render import Renderer, body_texture
from stages.simulation.world import PAPER_PX_PER_MM, Params

#: Frame size and scale of the picture: the paper's 500 px/mm, a 1 mm larva 500 px long.
SIZE = (900, 420)
PX_PER_MM = 500.0


def picture_pose() -> np.ndarray:
    """A gently bent larva lying left (tail) to right (head), in the picture's pixels."""
    plan = make_body_plan(length_px=500.0, width_ratio=0.27)
    arc = np.concatenate([[0.0], np.cumsum(plan.rest_lengths)])
    x = 200.0 + arc
    y = 210.0 + 18.0 * np.sin(np.linspace(0, np.pi, len(arc)))
    nodes = np.stack([x, y], axis=1)
    return contour_from_centerline(nodes[None], plan.half_widths[None])[0]


def head_up(pose: np.ndarray, width: int) -> np.ndarray:
    """The pose in the picture turned a quarter counter-clockwise (np.rot90's turn of a frame
    `width` px wide): the larva lying tail-left, head-right then faces up."""
    x, y = pose[:, 0], pose[:, 1]
    return np.stack([y, width - 1 - x], axis=1)


def head_up_panel(ax, image: np.ndarray, pose: np.ndarray) -> None:
    """The same larva facing up, its two sides named: the case the clockwise rule is most
    often misread in (side A is then the screen-LEFT edge)."""
    ax.imshow(image, cmap="gray", vmin=0, vmax=255)
    for side, points, colour in (
        ("side_a", pose[1:HEAD], "#ffd040"),
        ("side_b", pose[HEAD + 1 :], "#40e040"),
    ):
        ax.plot(*points.T, "o", ms=4, color=colour, mec="black", mew=0.4)
        x, y = points.mean(axis=0)
        left = x < pose[:, 0].mean()
        ax.text(
            x + (-70 if left else 70),
            y,
            f"{side}\n({'left' if left else 'right'})",
            color=colour,
            fontsize=9,
            ha="center",
            va="center",
        )
    for i, name in ((HEAD, "head"), (TAIL, "tail")):
        ax.plot(*pose[i], "o", ms=6, color="#ff4040" if i == HEAD else "#40a0ff", mec="black")
        ax.text(*(pose[i] + [0, -30 if i == HEAD else 30]), name, color="white", ha="center")
    ax.set_title("facing up: side_a is the left edge", fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])


def write_picture(out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pose = picture_pose()
    look = Params().look.scaled(PX_PER_MM / PAPER_PX_PER_MM)
    renderer = Renderer(
        *SIZE, look, body_texture(np.random.default_rng(0)), np.random.default_rng(1)
    )
    calcium = np.zeros(11)
    calcium[3:5] = 0.8  # a contraction wave in A5-A4, as the videos show it
    image = renderer.render(pose, calcium, 1.0)

    fig, (ax, up) = plt.subplots(
        1, 2, figsize=(15, 6), dpi=110, gridspec_kw={"width_ratios": [900, 300]}
    )
    ax.imshow(image, cmap="gray", vmin=0, vmax=255)
    ax.plot(*np.vstack([pose, pose[:1]]).T, color="#00d0d0", lw=0.8)
    for i in range(1, 11):
        ax.plot(*pose[[i, N_KEYPOINTS - i]].T, color="#00d0d0", lw=0.6, alpha=0.7)
    centre = pose.mean(axis=0)
    for i, (x, y) in enumerate(pose):
        colour = "#ff4040" if i == HEAD else ("#40a0ff" if i == TAIL else "#ffffff")
        ax.plot(x, y, "o", ms=6, color=colour, mec="black", mew=0.5)
        away = np.array([x, y]) - centre
        away = away / max(np.linalg.norm(away), 1e-9)
        tx, ty = np.array([x, y]) + away * (60 if i in (HEAD, TAIL) else 42)
        ax.annotate(
            f"{i} {KEYPOINT_NAMES[i]}",
            (x, y),
            (tx, ty),
            fontsize=7,
            color="white",
            ha="center",
            va="center",
            rotation=0 if i in (HEAD, TAIL) else (60 if y < centre[1] else -60),
            arrowprops={"arrowstyle": "-", "color": "#808080", "lw": 0.5},
        )
    ax.annotate(
        "",
        xy=(pose[6][0] + 20, pose[6][1] - 75),
        xytext=(pose[4][0] - 20, pose[4][1] - 75),
        arrowprops={"arrowstyle": "->", "color": "#ffd040", "lw": 1.5},
    )
    ax.text(
        pose[5][0],
        pose[5][1] - 95,
        "clockwise on screen: tail -> side_a -> head -> side_b",
        color="#ffd040",
        fontsize=9,
        ha="center",
    )
    ax.set_title(
        "The 22 keypoints: 0 = tail (blunt end), 11 = head (pointed end, dark mouth hooks); "
        "pairs (i, 22 - i) face each other across the body",
        fontsize=9,
    )
    ax.set_xticks([])
    ax.set_yticks([])
    head_up_panel(up, np.rot90(image), head_up(pose, SIZE[0]))
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
