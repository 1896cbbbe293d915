"""The laboratory: the command line, the experiments and their records, the figures. Importing
any part of it plugs the experiments' options into mse2c (lab/variants.py)."""

from lab import variants  # noqa: F401  (mse2c's section 5 gains the laboratory's options)
