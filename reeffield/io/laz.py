"""The cloud as LAZ (compressed LAS 1.4), for Potree, PDAL, QGIS and LAStools.

Point format 7 (x, y, z, 16-bit RGB, GPS time): the benthic class in ``classification`` (LAS 1.4's
8 bits hold every Coralscapes id), the point's confidence as the extra dimension ``confidence``
(float32), and the class names in the standard "Classification lookup" record (LASF_Spec, record 0).
The header carries the units and the local engineering CRS as OGC WKT (as LAS 1.4 asks for the
point formats 6-10); coordinates are stored at 0.1 mm (or 1e-4 model units). Written with
``laspy`` and its ``lazrs`` backend, streamed from the PLY a chunk at a time.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..classes import ClassTable
from .atomic import atomic_path
from .ply import ply_chunks

QUANTUM = 1e-4  # coordinates stored as integers of this many units


def local_wkt(metric: bool) -> str:
    """OGC WKT 1 of the map's local engineering frame: x, y, z of the levelled map, +z up."""
    unit = 'UNIT["metre",1,AUTHORITY["EPSG","9001"]]' if metric else 'UNIT["model unit",1]'
    name = "reeffield local map frame" + ("" if metric else " (model units, no metric scale)")
    return (f'LOCAL_CS["{name}",LOCAL_DATUM["dive start (levelled, +z up, +x along the path)",0],{unit},'
            'AXIS["X",EAST],AXIS["Y",NORTH],AXIS["Z",UP]]')


def classification_lookup(table: ClassTable):
    """LAS 1.4's Classification lookup record: each class id with its name (at most 15 ASCII bytes;
    readers keep letters, digits and spaces)."""
    import laspy

    lookup = laspy.vlrs.known.ClassificationLookupVlr()
    for c in table:
        lookup[c.id] = c.name.encode("ascii", "replace").decode("ascii")[:15]
    return lookup


def write_laz(path: Path, ply_path: Path, table: ClassTable, metric: bool, version: str, lower=None) -> int:
    """Write the PLY cloud at ``ply_path`` as LAZ at ``path``; returns the number of points.
    ``lower``: the cloud's lowest x, y, z where the caller knows them (the header's offsets);
    otherwise one more pass over the cloud finds them."""
    import laspy

    if lower is None:
        lower = np.full(3, np.inf)
        for v in ply_chunks(ply_path):
            if len(v):
                lower = np.minimum(lower, [v["x"].min(), v["y"].min(), v["z"].min()])
    lower = np.asarray(lower, np.float64)
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.offsets = np.floor(np.where(np.isfinite(lower), lower, 0.0))
    header.scales = np.full(3, QUANTUM)
    header.add_extra_dim(laspy.ExtraBytesParams(name="confidence", type=np.float32,
                                                description="mean softmax probability"))
    header.system_identifier = "reeffield"[:32]
    header.generating_software = f"reeffield {version}"[:32]
    header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(local_wkt(metric)))
    header.global_encoding.wkt = True
    header.vlrs.append(classification_lookup(table))
    n = 0
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f, laspy.open(f, mode="w", header=header, do_compress=True, closefd=False) as out:
            for v in ply_chunks(ply_path):
                rec = laspy.ScaleAwarePointRecord.zeros(len(v), header=header)
                rec.x, rec.y, rec.z = v["x"].astype(np.float64), v["y"].astype(np.float64), v["z"].astype(np.float64)
                # 8-bit colour to LAS's 16 bits: 255 -> 65535 (x 257), as PDAL and CloudCompare read it
                rec.red, rec.green, rec.blue = (v[k].astype(np.uint16) * 257 for k in ("red", "green", "blue"))
                rec.classification = v["scalar_class"]
                rec.confidence = v["scalar_confidence"]
                out.write_points(rec)
                n += len(v)
    return n


def read_laz(path: Path):
    """(LasData, WKT of its CRS, {class id: name} of its lookup record) of a LAZ written here."""
    import laspy

    las = laspy.read(path)
    wkt, names = None, {}
    for vlr in las.header.vlrs:
        if isinstance(vlr, laspy.vlrs.known.WktCoordinateSystemVlr):
            wkt = vlr.string
        elif isinstance(vlr, laspy.vlrs.known.ClassificationLookupVlr):
            names = dict(vlr.lookups)
    return las, wkt, names
