"""The ``deltasync`` command line: one module per verb (design, simulate, launch, inspect)."""
