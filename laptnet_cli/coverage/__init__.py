"""(4) ``laptnet coverage``: what the LiDAR-aided lift reaches. counts.py (lifted feature cells per
grid cell, GT cells reached), format.py (the ``laptnet-coverage`` folder), stage.py (the command)."""
