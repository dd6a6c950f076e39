"""python -m bench.drill: `corsair drill` (bench/drill/run.py)."""

import sys

from bench.drill.run import main

sys.exit(main())
