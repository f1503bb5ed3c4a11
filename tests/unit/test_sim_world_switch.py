"""The sim replaces its world on a SimWorldCommand, only while the arm is idle; its controller halts without a driver."""
import argparse
import threading

from shared.bus import FakeNetwork
from shared.clock import ManualClock
from shared.messages import SimWorldCommand
from services.sim.main import Sim


def _sim(net):
    bus = net.bus("sim", ManualClock())
    parser = argparse.ArgumentParser()
    Sim.add_arguments(parser)     # the service's own defaults, so a new option needs no test edit
    args = parser.parse_args(["--scene", "sample_container", "--speed", "0", "--can-interface", "virtual",
                              "--can-channel", "world-switch-test"])
    args.instance = "sim"
    sim = Sim(bus, threading.Event(), args)
    sim.setup()
    return sim


def test_world_switch_loads_scene_and_material_and_announces_it():
    net = FakeNetwork()
    sim = _sim(net)
    try:
        net.bus("harness").publisher("sim_world").put(SimWorldCommand(scene="four_cylinders_sand", material="soybean"))
        assert sim.core.world_requests
        sim.core.switch_world()
        assert not sim.core.world_requests
        assert sim.core.scene.material.name == "soybean" and sim.core.scene.objects
        announced = net.messages("scene")[-1]
        assert announced.material == "soybean" and len(announced.objects) == len(sim.core.scene.objects)
        assert sim.core.arm.bed is sim.core.bed
    finally:
        sim.close()


def test_world_switch_waits_while_the_probe_is_buried():
    net = FakeNetwork()
    sim = _sim(net)
    try:
        sim.core.arm.buried = True
        sim.core.world_requests.append(SimWorldCommand(scene="sandbox_square"))
        sim.core.switch_world()
        assert sim.core.world_requests and sim.core.scene.name == "sample_container"
    finally:
        sim.close()


def test_the_controller_halts_when_the_arm_driver_is_gone():
    """Like a UR whose RTDE control client vanished: no motion goes on without its driver."""
    net = FakeNetwork()
    sim = _sim(net)
    try:
        driver = net.bus("arm_driver")
        driver.liveliness_token("rover/alive/arm_driver")
        sim.core.arm.mode = "moving"
        driver.close()
        assert sim.core.arm.mode == "halted" and sim.counters["driver_lost_halts"] == 1
        assert net.messages("arm_hw_state")[-1].mode == "halted"     # reported at once
    finally:
        sim.close()
