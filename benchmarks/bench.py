"""Throughput benchmark of td3 against Stable-Baselines3 TD3 and SBX TD3, and against the machine.

Run from the repository root::

    python benchmarks/bench.py --env Ant-v5 --steps 3000 --start-steps 1000 \\
        --seeds-parallel 2 --buffer-rss --json bench.json

``--help`` lists the flags (``--no-peers`` measures td3 alone). The code is the ``speed`` package next
to this file, one module a job; its docstring (``speed/__init__.py``) is the method: what is timed, how,
and what each figure counts. This script is also what every worker subprocess runs (with the hidden
``--worker`` flags), so it stays the one entry point.
"""

import sys

from speed.report import main

if __name__ == "__main__":
    sys.exit(main())
