"""CoPeD (collaborative perception dataset) ROS1 bags: import into, and export from, the caml-seg
dataset format. See docs/coped.md and datasets/README.md.

- :func:`import_coped` (``caml-seg import-coped``): bags → dataset.
- :func:`export_bags` (``caml-seg generate --format coped-bag``): dataset → CoPeD-style bags.

``rosbags`` is imported lazily, inside the functions that read or write bags.
"""

from caml_seg.coped.bags import Topics
from caml_seg.coped.exporter import export_bags
from caml_seg.coped.importer import ImportOptions, ImportReport, format_summary, import_coped

__all__ = ["ImportOptions", "ImportReport", "Topics", "export_bags", "format_summary", "import_coped"]
