"""`python -m elasticurve`: solve a scene (the default one without options), print a summary,
save a picture; `python -m elasticurve sweep ...` draws a sweep. See `_cli` and `--help`.

The default scene is the paper's incompatible helix (kbar = 0.7, taubar = 0.4) on the unit
cylinder, gamma = 0.1, nu = 0.5, extensible, tethered at (0, 0) and started along the
heading of the helix's own pitch. The CLI is an application, so unlike the library it
switches JAX to float64 itself and turns on the persistent compilation cache
(`ec.enable_cache`), whose stored programs let a second run solve without tracing or
compiling.
"""

import sys

from elasticurve._cli import main

if __name__ == "__main__":
    sys.exit(main())
