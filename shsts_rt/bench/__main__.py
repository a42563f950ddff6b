"""``python -m shsts_rt.bench --daemon-child HOST PORT TICKS STATE_DIR``: the benchmark's daemon child."""

import sys

from .load import _child_main
from .plan import EXIT_CONFIG

if len(sys.argv) == 6 and sys.argv[1] == "--daemon-child":
    raise SystemExit(_child_main(sys.argv[2:]))
print("usage: shsts-rt bench [--quick] --out DIR", file=sys.stderr)
raise SystemExit(EXIT_CONFIG)
