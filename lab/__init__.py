"""The laboratory: the command line, the experiments and their records, the figures. Importing
any part of it plugs the experiments' options into mse2c (lab/variants.py) and puts a faster,
bit-identical col2im in place of mse2c's plain one (lab/fast.py)."""

from lab import fast, variants  # noqa: F401  (a faster col2im; section 5 gains the options)
