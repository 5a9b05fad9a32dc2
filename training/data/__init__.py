"""Data stage: readers of AIS sources, cleaning, voyages, resampling, the prepared dataset."""
