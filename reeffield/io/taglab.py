"""A TagLab project beside the maps: TagLab (the open tool reef scientists outline colonies in)
opens ``reef.taglab.json`` with the ortho colour map and the DEM loaded as one map's channels, and
the Coralscapes classes as its labels dictionary (``reef.taglab-dictionary.json``, which TagLab's
dictionary editor loads too).

The layout is the one TagLab's own ``Project``/``Image``/``Channel``/``Label`` save and load
(cnr-isti-vclab/TagLab, source/Project.py): a ``labels`` dict by name ({id, name, description,
fill, border, visible}), ``images`` with ``channels`` [{filename, type: RGB|DEM}], the pixel size
``map_px_to_mm_factor`` (millimetres per pixel, a string), ``acquisition_date`` (YYYY-MM-DD) and
``georef_filename``. Channel paths are absolute: TagLab resolves relative ones against its own
folder. TagLab takes maps up to 32767 pixels a side.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..classes import ClassTable

BORDER = [200, 200, 200]
MAX_SIDE = 32767  # TagLab refuses larger maps


def taglab_labels(table: ClassTable) -> dict:
    """TagLab's labels dictionary: one entry per class (by name), plus the ``Empty`` it requires."""
    labels = {"Empty": {"id": "Empty", "name": "Empty", "description": None, "fill": [127, 127, 127],
                        "border": BORDER, "visible": True}}
    for c in table:
        labels[c.name] = {"id": c.name, "name": c.name, "description": f"Coralscapes class {c.id}",
                          "fill": [int(x) for x in c.color], "border": BORDER, "visible": True}
    return labels


def taglab_dictionary(table: ClassTable) -> dict:
    """The stand-alone dictionary file TagLab's dictionary editor loads (``Name``, ``Description``,
    ``Labels`` as a list)."""
    labels = [v for k, v in taglab_labels(table).items() if k != "Empty"]
    return {"Name": "Coralscapes (reeffield)",
            "Description": "The Coralscapes benthic classes and colours reeffield's segmentation labels with",
            "Labels": labels}


def taglab_project(name: str, date: str, rgb_path: Path, dem_path: Path, shape: tuple[int, int], cell: float,
                   metric: bool, table: ClassTable) -> dict:
    """The project: one map (``name``, acquired on ``date``, YYYY-MM-DD) of ``shape`` (rows, cols)
    pixels of ``cell`` (metres when ``metric``) with its RGB and DEM channels."""
    rows, cols = shape
    # TagLab's scale is millimetres per pixel; without a metric scale there is none to give
    mm_per_px = cell * 1000.0 if metric else 1.0
    image = {"rect": [0.0, 0.0, 0.0, 0.0], "map_px_to_mm_factor": f"{mm_per_px:.6g}", "width": cols, "height": rows,
             "annotations": [], "layers": [],
             "channels": [{"filename": str(Path(rgb_path).resolve()), "type": "RGB"},
                          {"filename": str(Path(dem_path).resolve()), "type": "DEM"}],
             "id": name, "name": name, "workspace": [], "export_dataset_area": [], "acquisition_date": date,
             "georef_filename": str(Path(dem_path).resolve()), "metadata": {}, "grid": None}
    return {"filename": None, "working_area": None, "dictionary_name": "Coralscapes (reeffield)",
            "dictionary_description": "The Coralscapes benthic classes reeffield labels with",
            "labels": taglab_labels(table), "images": [image], "correspondences": {}, "genet": {},
            "region_attributes": {"name": "", "description": "", "data": []}, "spatial_reference_system": None,
            "metadata": {"made by": "reeffield map", "units": "metres" if metric else "model units"},
            "image_metadata_template": {}}


def project_text(project: dict) -> str:
    return json.dumps(project, indent=1) + "\n"
