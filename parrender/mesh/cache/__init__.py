"""Binary kd-tree cache: one portable file per built tree, mapped back with zero copies.

Modules, one job each
---------------------
``format``    the file layout, its constants, the header's typed form, errors, checksums and the
              producer fingerprint.
``write``     ``save_tree``: one atomic, durable write.
``header``    ``read_header`` and ``check_expect``: everything decided without reading an array.
``load``      ``open_cache`` / ``load_tree``: map, verify, validate; ``leaf_range_views`` for a
              DB worker's share.
``validate``  the content checks every load runs (the tables, the leaf geometry).
"""

from .format import (
    ALIGN,
    FORMAT_VERSION,
    MAGIC,
    ArrayEntry,
    CacheError,
    CacheHeader,
    CacheWarning,
    Expect,
    Verify,
    file_id,
    producer_info,
)
from .header import check_expect, read_header
from .load import CacheFile, LoadedCache, leaf_range_views, load_tree, open_cache
from .validate import validate_leaf_geometry, validate_tables
from .write import save_tree

__all__ = [
    "ALIGN",
    "FORMAT_VERSION",
    "MAGIC",
    "ArrayEntry",
    "CacheError",
    "CacheFile",
    "CacheHeader",
    "CacheWarning",
    "Expect",
    "LoadedCache",
    "Verify",
    "check_expect",
    "file_id",
    "leaf_range_views",
    "load_tree",
    "open_cache",
    "producer_info",
    "read_header",
    "save_tree",
    "validate_leaf_geometry",
    "validate_tables",
]
