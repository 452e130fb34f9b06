"""The ``laptnet-coverage`` output (spec §6): count shards and their manifest."""

from __future__ import annotations

FORMAT = "laptnet-coverage"
