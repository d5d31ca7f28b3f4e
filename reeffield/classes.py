"""Benthic taxonomy: class ids, names, colours, roles and the cover groups field scientists report.

The default table is the Coralscapes taxonomy (39 classes, ids 1–39, 0 = unlabeled). A model's own
class table (its ``reeffield.classes`` metadata) always wins over this default; it is turned into a
:class:`ClassTable` with :meth:`ClassTable.from_metadata`, and classes it names that Coralscapes also
names inherit their roles and group by name.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

IGNORE_IN_POINT_CLOUD = "ignore_in_point_cloud"
IGNORE_IN_COVER = "ignore_in_cover"

# Cover groups (the roll-up a reef survey reports). None = not part of cover at all.
HARD_CORAL_ALIVE = "hard coral alive"
BLEACHED = "bleached coral"
DEAD_CORAL = "dead coral"
ALGAE = "algae"
ABIOTIC = "abiotic"
SEAGRASS = "seagrass"
OTHER_FAUNA = "other fauna"
COVER_GROUPS = (HARD_CORAL_ALIVE, BLEACHED, DEAD_CORAL, ALGAE, ABIOTIC, SEAGRASS, OTHER_FAUNA)

_P = IGNORE_IN_POINT_CLOUD
_C = IGNORE_IN_COVER

# id, name, (r, g, b), roles, group — the Coralscapes taxonomy.
_CORALSCAPES: tuple[tuple[int, str, tuple[int, int, int], tuple[str, ...], str | None], ...] = (
    (0, "unlabeled", (255, 255, 255), (_C,), None),
    (1, "seagrass", (125, 222, 125), (), SEAGRASS),
    (2, "trash", (255, 0, 134), (), ABIOTIC),
    (3, "other coral dead", (114, 60, 61), (), DEAD_CORAL),
    (4, "other coral bleached", (250, 224, 225), (), BLEACHED),
    (5, "sand", (194, 178, 128), (), ABIOTIC),
    (6, "other coral alive", (224, 118, 119), (), HARD_CORAL_ALIVE),
    (7, "human", (255, 0, 0), (_P, _C), None),
    (8, "transect tools", (8, 205, 12), (_P, _C), None),
    (9, "fish", (255, 255, 0), (_P, _C), None),
    (10, "algae covered substrate", (125, 163, 125), (), ALGAE),
    (11, "other animal", (0, 255, 255), (), OTHER_FAUNA),
    (12, "unknown hard substrate", (125, 125, 125), (), ABIOTIC),
    (13, "background", (29, 162, 216), (_P, _C), None),
    (14, "dark", (31, 31, 31), (_C,), None),
    (15, "transect line", (0, 255, 0), (_C,), None),
    (16, "massive/meandering bleached", (255, 248, 228), (), BLEACHED),
    (17, "massive/meandering alive", (236, 150, 21), (), HARD_CORAL_ALIVE),
    (18, "rubble", (161, 153, 128), (), ABIOTIC),
    (19, "branching bleached", (252, 231, 240), (), BLEACHED),
    (20, "branching dead", (123, 50, 86), (), DEAD_CORAL),
    (21, "millepora", (244, 150, 115), (), HARD_CORAL_ALIVE),
    (22, "branching alive", (226, 91, 157), (), HARD_CORAL_ALIVE),
    (23, "massive/meandering dead", (134, 86, 18), (), DEAD_CORAL),
    (24, "clam", (189, 255, 234), (), OTHER_FAUNA),
    (25, "acropora alive", (236, 128, 255), (), HARD_CORAL_ALIVE),
    (26, "sea cucumber", (0, 231, 255), (), OTHER_FAUNA),
    (27, "turbinaria", (228, 255, 119), (), HARD_CORAL_ALIVE),
    (28, "table acropora alive", (189, 119, 255), (), HARD_CORAL_ALIVE),
    (29, "sponge", (240, 80, 80), (), OTHER_FAUNA),
    (30, "anemone", (0, 255, 189), (), OTHER_FAUNA),
    (31, "pocillopora alive", (255, 146, 150), (), HARD_CORAL_ALIVE),
    (32, "table acropora dead", (85, 53, 116), (), DEAD_CORAL),
    (33, "meandering bleached", (251, 243, 216), (), BLEACHED),
    (34, "stylophora alive", (255, 111, 194), (), HARD_CORAL_ALIVE),
    (35, "sea urchin", (0, 142, 255), (), OTHER_FAUNA),
    (36, "meandering alive", (230, 193, 0), (), HARD_CORAL_ALIVE),
    (37, "meandering dead", (119, 100, 14), (), DEAD_CORAL),
    (38, "crown of thorn", (179, 245, 234), (), OTHER_FAUNA),
    (39, "dead clam", (89, 155, 134), (), OTHER_FAUNA),
)

# Ids the code refers to by meaning (Coralscapes numbering).
UNLABELED = 0
SEAGRASS_ID = 1
SAND = 5
HUMAN = 7
TRANSECT_TOOLS = 8
FISH = 9
ALGAE_SUBSTRATE = 10
HARD_SUBSTRATE = 12
BACKGROUND = 13
DARK = 14
TRANSECT_LINE = 15
MASSIVE_BLEACHED = 16
MASSIVE_ALIVE = 17
RUBBLE = 18
BRANCHING_BLEACHED = 19
BRANCHING_DEAD = 20
BRANCHING_ALIVE = 22
MASSIVE_DEAD = 23
TABLE_ALIVE = 28
TABLE_DEAD = 32

# Always left out of cover whatever their roles say (DESIGN.md: dark, transect line, unlabeled).
_NEVER_IN_COVER = {"unlabeled", "dark", "transect line"}


@dataclass(frozen=True)
class BenthicClass:
    id: int
    name: str
    color: tuple[int, int, int]
    roles: tuple[str, ...] = ()
    group: str | None = None

    @property
    def in_point_cloud(self) -> bool:
        return IGNORE_IN_POINT_CLOUD not in self.roles

    @property
    def in_cover(self) -> bool:
        return IGNORE_IN_COVER not in self.roles and self.name not in _NEVER_IN_COVER

    @property
    def hex(self) -> str:
        return "#{:02x}{:02x}{:02x}".format(*self.color)


@dataclass(frozen=True)
class ClassTable:
    """An ordered set of classes; ``classes[i]`` is the class of a model's output channel ``i``."""

    classes: tuple[BenthicClass, ...]

    def __post_init__(self) -> None:
        ids = [c.id for c in self.classes]
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate class ids in class table: {ids}")
        if any(not 0 <= i <= 255 for i in ids):
            raise ValueError("class ids must fit in a byte (0–255)")

    def __len__(self) -> int:
        return len(self.classes)

    def __iter__(self):
        return iter(self.classes)

    def by_id(self, class_id: int) -> BenthicClass:
        for c in self.classes:
            if c.id == class_id:
                return c
        raise KeyError(class_id)

    @property
    def ids(self) -> np.ndarray:
        """Class id of each channel, ``(C,)`` uint8."""
        return np.array([c.id for c in self.classes], dtype=np.uint8)

    def lut(self, attribute: str) -> np.ndarray:
        """Boolean lookup ``(256,)`` indexed by class id: ``in_point_cloud`` or ``in_cover``."""
        table = np.zeros(256, dtype=bool)
        for c in self.classes:
            table[c.id] = getattr(c, attribute)
        return table

    def color_lut(self) -> np.ndarray:
        """RGB lookup ``(256, 3)`` uint8 indexed by class id (unknown ids are black)."""
        table = np.zeros((256, 3), dtype=np.uint8)
        for c in self.classes:
            table[c.id] = c.color
        return table

    def subset(self, ids) -> ClassTable:
        return ClassTable(tuple(self.by_id(int(i)) for i in ids))

    def to_metadata(self) -> list[dict]:
        """The ``reeffield.classes`` metadata value of the ONNX contract."""
        return [{"id": c.id, "name": c.name, "color": list(c.color)} for c in self.classes]

    @classmethod
    def from_metadata(cls, entries: list[dict]) -> ClassTable:
        """Build from a model's ``reeffield.classes``; roles and group come from Coralscapes by name,
        unless the entry carries its own ``roles`` / ``group``."""
        known = {c.name: c for c in CORALSCAPES.classes}
        out = []
        for e in entries:
            ref = known.get(e["name"])
            roles = tuple(e.get("roles", ref.roles if ref else ()))
            group = e.get("group", ref.group if ref else None)
            out.append(BenthicClass(int(e["id"]), str(e["name"]), tuple(int(v) for v in e["color"]), roles, group))
        return cls(tuple(out))


CORALSCAPES = ClassTable(tuple(BenthicClass(i, n, c, r, g) for i, n, c, r, g in _CORALSCAPES))
