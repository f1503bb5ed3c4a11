"""Independent physics for the detector: LIGGGHTS (DEM) force traces of a probe raking a granular bed.

deck.py writes a LIGGGHTS deck for a scene (bed, grains, spiral probe path, optional object), run.py
runs it and turns the probe's force into the CSV `grains calibrate --csv` / `grains detect --csv`
read, judge.py calibrates and judges the detector on a set of such traces (issue 16, section 1).
Tools only: no service imports this package.
"""
