"""GRAINS granular force simulator: a pure library (numpy/scipy only, never zenoh).

    from services.sim import load_scene, simulate_trace
    trace = simulate_trace(load_scene("four_cylinders_sand"), "spiral", (0.12, 0.195), (0.40, 0.195), mv=0.2)
"""
from services.sim.ft_model import FTSensorModel
from services.sim.materials import MATERIALS, PLANETS, Material, gravity
from services.sim.physics import (GranularBed, PenetrationError, ProbeTruth, Trace, simulate_trace,
                                  ROD_DIAMETER_M, ROD_LENGTH_M, ROD_RADIUS_M)
from services.sim.scene import Box, Cylinder, Prism, RakeSpec, Scene, list_scenes, load_scene

__all__ = ["FTSensorModel", "MATERIALS", "PLANETS", "Material", "gravity", "GranularBed",
           "PenetrationError", "ProbeTruth", "Trace", "simulate_trace", "ROD_DIAMETER_M", "ROD_LENGTH_M",
           "ROD_RADIUS_M", "Box", "Cylinder", "Prism", "RakeSpec", "Scene", "list_scenes", "load_scene"]
