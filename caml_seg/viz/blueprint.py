"""The default Rerun layout: 2D views side by side on the left, the 3D scene and curves on the right.

::

    +--------------------------------------+-------------------------+
    | ground rgb | ground depth | ground GT |  3D: image colours /   |
    | aerial rgb | aerial depth | aerial GT |      class colours      |
    | pred m1    | pred m2      | ...       |  (tabs)                 |
    | error m1   | error m2     | ...       +-------------------------+
    |                                       |  mIoU per frame         |
    +--------------------------------------+-------------------------+

Predictions, ground truth and errors are drawn over the RGB image (Rerun blends a segmentation
image at half opacity over another image in the same view). ``python -m caml_seg.viz.blueprint
OUT.rbl`` saves the dataset-browsing layout as a file to open next to any recording.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence

import rerun.blueprint as rrb

from caml_seg.viz.entities import path

APP_ID = "caml-seg"


def _title(role: str, agents: Mapping[str, str], what: str) -> str:
    name = agents.get(role, role)
    return f"{role} · {what}" if name == role else f"{role} ({name}) · {what}"


def _overlay(origin_role: str, layer: str, name: str) -> rrb.Spatial2DView:
    """A 2D view of ``layer`` over the robot's RGB image."""
    return rrb.Spatial2DView(origin=origin_role, name=name,
                             contents=[f"+ /{path(origin_role, 'rgb')}", f"+ /{layer}"])


def robot_row(role: str, agents: Mapping[str, str]) -> rrb.Horizontal:
    return rrb.Horizontal(
        rrb.Spatial2DView(origin=role, name=_title(role, agents, "rgb"), contents=[f"+ /{path(role, 'rgb')}"]),
        rrb.Spatial2DView(origin=role, name=_title(role, agents, "depth"), contents=[f"+ /{path(role, 'depth')}"]),
        _overlay(role, path(role, "label"), _title(role, agents, "ground truth")),
    )


def scene_tabs(roles: Sequence[str]) -> rrb.Tabs:
    """Two 3D views of the same scene: points coloured by image, and by class."""
    def view(name: str, hide: str) -> rrb.Spatial3DView:
        contents = ["+ /world/**", *[f"- /{path('world', r, 'points', hide)}" for r in roles]]
        return rrb.Spatial3DView(origin="world", name=name, contents=contents)

    return rrb.Tabs(view("3D · image colours", "class"), view("3D · class colours", "rgb"))


def default_blueprint(agents: Mapping[str, str], models: Sequence[str] = (), ego: str = "ground") -> rrb.Blueprint:
    """Layout for robots ``agents`` (role → dataset agent name) and predictions of ``models``."""
    roles = [r for r in ("ground", "aerial") if r in agents]
    left: list = [robot_row(r, agents) for r in roles]
    if models:
        left.append(rrb.Horizontal(*[_overlay(ego, path(ego, "pred", m), f"prediction · {m}") for m in models]))
        left.append(rrb.Horizontal(*[_overlay(ego, path(ego, "error", m), f"error · {m}") for m in models]))
    right: list = [scene_tabs(roles)]
    if models:
        right.append(rrb.TimeSeriesView(origin="metrics", name="mIoU"))
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(*left), rrb.Vertical(*right, row_shares=[3, 2][: len(right)]),
                       column_shares=[3, 2]),
        collapse_panels=False,
    )


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1 or not argv[0].endswith(".rbl"):
        print("usage: python -m caml_seg.viz.blueprint OUT.rbl", file=sys.stderr)
        return 2
    default_blueprint({"ground": "ground", "aerial": "aerial"}).save(APP_ID, argv[0])
    print(f"wrote {argv[0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
