"""Print the N-th ```bash block (1-based) of README.md's "Set-up" section, joined into one line.

.ci/run runs README's commands from README itself, so CI and the README cannot drift apart.
"""

import re
import sys
from pathlib import Path

readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
section = readme.split("\n## Set-up", 1)[1].split("\n## ", 1)[0]
blocks = re.findall(r"```bash\n(.*?)```", section, flags=re.S)
block = blocks[int(sys.argv[1]) - 1]
print(" ".join(line.rstrip("\\").strip() for line in block.strip().splitlines()))
