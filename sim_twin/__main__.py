"""`python -m sim_twin --config FILE` is `python -m sim_twin.serve --config FILE`."""

from .serve import main

raise SystemExit(main())
