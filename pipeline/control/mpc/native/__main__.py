"""``python -m pipeline.control.mpc.native [workflow.toml]``: build the compiled MPC (./dev)."""

from pipeline.control.mpc.native.build import main

raise SystemExit(main())
