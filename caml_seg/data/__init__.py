"""The shared dataset format (torch-free) and, in ``torch_dataset``, its PyTorch view."""

from caml_seg.data.format import (
    IGNORE_INDEX,
    MODALITIES,
    ROLES,
    DatasetInfo,
    DatasetReader,
    DatasetWriter,
    depth_to_mm,
    load_info,
    mm_to_depth,
    read_png,
)
from caml_seg.data.pairing import Pairing, pair_by_stamp

__all__ = [
    "IGNORE_INDEX",
    "MODALITIES",
    "ROLES",
    "DatasetInfo",
    "DatasetReader",
    "DatasetWriter",
    "Pairing",
    "depth_to_mm",
    "load_info",
    "mm_to_depth",
    "pair_by_stamp",
    "read_png",
]
