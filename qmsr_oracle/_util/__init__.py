"""Leaf helpers of the package (atomic outputs, HDF5 row runs, JSON, progress bars): they import nothing of qmsr_oracle."""
