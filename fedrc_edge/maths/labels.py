"""Label spaces: how raw mask values map to the class ids a model trains on.

Each space maps every 8-bit mask value to a train id (0..C-1) or 255 (ignore), and says
which raw values belong to it at all, so that stray values can be reported per file.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import FedrcError

IGNORE = 255

CITYSCAPES_CLASSES = (
    "road", "sidewalk", "building", "wall", "fence", "pole", "traffic light", "traffic sign",
    "vegetation", "terrain", "sky", "person", "rider", "car", "truck", "bus", "train",
    "motorcycle", "bicycle",
)
CAMVID_CLASSES = (
    "sky", "building", "pole", "road", "pavement", "tree", "sign symbol", "fence", "car",
    "pedestrian", "bicyclist",
)

# Cityscapes labelId -> trainId, from cityscapesScripts' helpers/labels.py (ids 0..33).
CITYSCAPES_LABELID_TO_TRAINID = (
    255, 255, 255, 255, 255, 255, 255, 0, 1, 255, 255, 2, 3, 4, 255, 255, 255, 5, 255, 6,
    7, 8, 9, 10, 11, 12, 13, 14, 15, 255, 255, 16, 17, 18,
)

# CARLA >= 0.9.14 semantic tags (they follow Cityscapes) -> Cityscapes trainId.
# RoadLine (24) counts as road, as lane markings do in Cityscapes.
CARLA_TAG_TO_TRAINID = {
    1: 0, 2: 1, 3: 2, 4: 3, 5: 4, 6: 5, 7: 6, 8: 7, 9: 8, 10: 9, 11: 10, 12: 11, 13: 12,
    14: 13, 15: 14, 16: 15, 17: 16, 18: 17, 19: 18, 24: 0,
}
CARLA_TAGS = 29  # 0 Unlabeled .. 28 GuardRail


@dataclass(frozen=True)
class LabelSpace:
    """A mask label space. ``target`` names the train-id space its values map into."""

    name: str
    target: str
    classes: tuple[str, ...]
    lut: np.ndarray  # uint8[256]: raw value -> train id or 255
    valid: np.ndarray  # bool[256]: raw values that belong to this space
    red_channel: bool = False  # raw CARLA frames carry the tag in the red channel

    @property
    def num_classes(self) -> int:
        return len(self.classes)

    def train_histogram(self, raw: np.ndarray) -> tuple[np.ndarray, int]:
        """(train-id pixel counts 0..C-1, pixels outside this space) from a histogram of raw
        mask values; the mapped mask itself is never built."""
        mapped = np.bincount(self.lut, weights=raw, minlength=256).astype(np.int64)
        return mapped[: self.num_classes], int(raw[~self.valid].sum())

    def map(self, mask: np.ndarray) -> tuple[np.ndarray, int]:
        """(train-id mask, number of pixels whose raw value is outside this space)."""
        hist = np.bincount(mask.reshape(-1), minlength=256)
        outside = int(hist[~self.valid].sum())
        return self.lut[mask], outside


def raw_histogram(mask: np.ndarray) -> np.ndarray:
    """Counts of each 8-bit value (int64[256]). OpenCV's histogram is several times faster
    than numpy's bincount on uint8; its float32 counts are exact below 2**24 pixels."""
    if mask.size < 2**24:
        import cv2

        h = cv2.calcHist([np.ascontiguousarray(mask)], [0], None, [256], [0, 256])
        return h.reshape(-1).astype(np.int64)
    return np.bincount(mask.reshape(-1), minlength=256).astype(np.int64)


def _space(name: str, target: str, classes: tuple[str, ...], table: dict[int, int],
           valid: range, red: bool = False) -> LabelSpace:
    lut = np.full(256, IGNORE, dtype=np.uint8)
    for raw, train in table.items():
        lut[raw] = train
    ok = np.zeros(256, dtype=bool)
    ok[list(valid)] = True
    return LabelSpace(name, target, classes, lut, ok, red)


SPACES: dict[str, LabelSpace] = {
    s.name: s
    for s in (
        _space("cityscapes-labelid", "cityscapes-trainid", CITYSCAPES_CLASSES,
               dict(enumerate(CITYSCAPES_LABELID_TO_TRAINID)), range(34)),
        _space("cityscapes-trainid", "cityscapes-trainid", CITYSCAPES_CLASSES,
               {i: i for i in range(19)}, [*range(19), IGNORE]),  # type: ignore[arg-type]
        _space("camvid11", "camvid11", CAMVID_CLASSES, {i: i for i in range(11)}, range(12)),
        _space("carla", "cityscapes-trainid", CITYSCAPES_CLASSES, CARLA_TAG_TO_TRAINID,
               range(CARLA_TAGS), red=True),
    )
}


# Colours of the model-side spaces' classes, RGB: Cityscapes' official train-id colours (its
# labels.py) and the CamVid palette of the SegNet release the 11-class CamVid comes from.
PALETTES: dict[str, tuple[tuple[int, int, int], ...]] = {
    "cityscapes-trainid": (
        (128, 64, 128), (244, 35, 232), (70, 70, 70), (102, 102, 156), (190, 153, 153),
        (153, 153, 153), (250, 170, 30), (220, 220, 0), (107, 142, 35), (152, 251, 152),
        (70, 130, 180), (220, 20, 60), (255, 0, 0), (0, 0, 142), (0, 0, 70), (0, 60, 100),
        (0, 80, 100), (0, 0, 230), (119, 11, 32)),
    "camvid11": (
        (128, 128, 128), (128, 0, 0), (192, 192, 128), (128, 64, 128), (60, 40, 222),
        (128, 128, 0), (192, 128, 128), (64, 64, 128), (64, 0, 128), (64, 64, 0),
        (0, 128, 192)),
}


# Training input size (H, W) by the model-side space, when none is given: CamVid at its native
# 360x480; Cityscapes (and CARLA, which follows it) at half of Cityscapes' 1024x2048.
DEFAULT_INPUT_SIZE = {"camvid11": (360, 480), "cityscapes-trainid": (512, 1024)}


def default_input_size(name: str) -> tuple[int, int]:
    """The input size a mask space trains at by default (see DEFAULT_INPUT_SIZE)."""
    return DEFAULT_INPUT_SIZE[target_space(name).name]


def palette(space: str) -> np.ndarray:
    """uint8[256, 3]: each train id's colour, black for ignore (255) and unused ids."""
    lut = np.zeros((256, 3), dtype=np.uint8)
    colours = PALETTES[space]
    lut[: len(colours)] = np.array(colours, dtype=np.uint8)
    return lut


def label_space(name: str) -> LabelSpace:
    space = SPACES.get(name)
    if space is None:
        raise FedrcError(f"unknown label space {name!r}; choose one of {', '.join(SPACES)}")
    return space


def target_space(name: str) -> LabelSpace:
    """The model-side space for a mask space name (e.g. cityscapes-labelid -> trainid)."""
    return SPACES[label_space(name).target]


def check_compatible(mask_space: LabelSpace, model_space: str, whose: str = "the masks",
                     chosen: str | None = None, training: bool = True) -> None:
    """Masks of ``mask_space`` can train or score a model predicting ``model_space``; else
    an error naming the space the user chose (``chosen``: init's --label-space) and the fix
    that fits the command (``training``: start from another checkpoint; scoring: score a
    model of that space)."""
    if mask_space.target == model_space:
        return
    picked = f" (from `fedrc init --label-space {chosen}`)" if chosen else ""
    fix = (f"start from a checkpoint made with `fedrc init --label-space {mask_space.name}`"
           if training else f"score a model that predicts {mask_space.target!r}, or logs "
           f"labelled in a space that maps to {model_space!r}")
    raise FedrcError(
        f"{whose} are in label space {mask_space.name!r}, but the model{picked} predicts "
        f"{model_space!r}: {fix}, or pass --label-space if the logs' metadata is wrong")
