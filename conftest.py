"""Repository-wide pytest set-up: keep the dataset index cache of the tests out of ~/.cache."""

import atexit
import os
import shutil
import tempfile

_cache_dir = tempfile.mkdtemp(prefix="laptnet-test-cache-")
os.environ["LAPTNET_CACHE_DIR"] = _cache_dir
atexit.register(shutil.rmtree, _cache_dir, ignore_errors=True)
