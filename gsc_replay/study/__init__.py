"""The study layer: training and evaluation stages, the sweep, tables and reports over typed results."""
