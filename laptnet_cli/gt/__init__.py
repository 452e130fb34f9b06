"""(2) ``laptnet gen-gt``: ground-truth BEV grids of box footprints and map polygons (spec §2, §3)."""
