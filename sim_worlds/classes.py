"""The one class table shared by the indoor and the outdoor world.

Ids are contiguous from 0 and the same in both worlds, so a model trained on one world can be
evaluated on the other; ``WORLD_CLASSES`` says which ids each world actually contains.
Colours follow Cityscapes where a Cityscapes class exists.
"""

from __future__ import annotations

CLASSES: list[dict] = [
    {"id": 0, "name": "floor", "color": [128, 64, 128], "about": "indoor floor"},
    {"id": 1, "name": "wall", "color": [102, 102, 156], "about": "indoor walls, door frames and ceiling"},
    {"id": 2, "name": "door", "color": [190, 153, 153], "about": "door leaves, indoor and outdoor"},
    {"id": 3, "name": "furniture", "color": [250, 170, 30], "about": "tables, benches, chairs, shelves"},
    {"id": 4, "name": "object", "color": [220, 220, 0], "about": "boxes, monitors, bins, crates"},
    {"id": 5, "name": "person", "color": [220, 20, 60], "about": "standing people"},
    {"id": 6, "name": "terrain", "color": [152, 251, 152], "about": "grass-covered ground (height field)"},
    {"id": 7, "name": "road", "color": [70, 130, 180], "about": "road, driveway, paved path"},
    {"id": 8, "name": "building", "color": [70, 70, 70], "about": "house walls, roofs, windows, chimneys"},
    {"id": 9, "name": "vegetation", "color": [107, 142, 35], "about": "trees and bushes"},
    {"id": 10, "name": "vehicle", "color": [0, 0, 142], "about": "cars and vans"},
    {"id": 11, "name": "fence", "color": [153, 153, 153], "about": "fence posts and rails"},
    {"id": 12, "name": "sky", "color": [135, 206, 235], "about": "outdoor background (nothing hit)"},
    {"id": 13, "name": "other", "color": [255, 0, 255], "about": "the robots themselves, lamp posts"},
]

CLASS_ID: dict[str, int] = {c["name"]: c["id"] for c in CLASSES}

#: Ids each world contains (both robots' views together, over a short sequence).
WORLD_CLASSES: dict[str, list[int]] = {
    "indoor": [CLASS_ID[n] for n in ("floor", "wall", "door", "furniture", "object", "person", "other")],
    "outdoor": [
        CLASS_ID[n]
        for n in (
            "door", "furniture", "object", "person", "terrain", "road", "building",
            "vegetation", "vehicle", "fence", "sky", "other",
        )
    ],
}
#: the registry of worlds (each built by its module, sim_worlds.indoor / sim_worlds.outdoor)
WORLDS = tuple(WORLD_CLASSES)

#: World z (m) of each world's ground plane, for registering the drone's view into the ground
#: camera through it (caml_seg.data.register, register_aerial=ground_plane). Indoor: the top of the
#: floor box (indoor.py; backprojected floor pixels of both robots: median z 0.000 m). Outdoor: the
#: asphalt's top (outdoor.py: road 0.04, driveways 0.05, paths 0.06, sidewalks 0.08, the terrain's
#: flat square 0, hills beyond |x|, |y| > 20 m), 4 cm from the terrain and from the sidewalks.
GROUND_PLANE_Z: dict[str, float] = {"indoor": 0.0, "outdoor": 0.04}

#: What background pixels (MuJoCo segmentation id -1) are labelled as in each world.
BACKGROUND_CLASS: dict[str, int] = {"indoor": 255, "outdoor": CLASS_ID["sky"]}


def class_table() -> list[dict]:
    """The table as written into dataset.json (id, name, color)."""
    return [{"id": c["id"], "name": c["name"], "color": list(c["color"])} for c in CLASSES]
