"""The oracle's profile sent to firmware_sim over CAN, open loop: how it is verified.

The end effector (:class:`firmware_sim.node.SimNode`, its plant with the FBG) runs in
lockstep on a bus pair; this side sends what the loop would, through the codec (DBC, E2E,
counters): the stage started, then each tick the DriveCommand with the setpoint the
oracle's run applied at that tick and a Sync; at the final depth the drive is disabled
and the node ramps it to zero for the rest. No measurement is read back: the end
effector's true tip after the run is what the profile does on the real code path.
"""

from __future__ import annotations

from firmware_sim.node import SimNode
from firmware_sim.plant import EndEffectorPlant
from hilctl.experiments.oracle.forward import OpenLoop, Trajectory
from hilctl.io.drive_link import DriveLink
from hilctl.io.lockstep_bus import lockstep_pair
from hilctl.io.protocol import Codec


def replay(plant: OpenLoop, traj: Trajectory) -> tuple[float, list[float]]:
    """(the end effector's final true tip, its true tip at each seed depth) after
    ``traj``'s setpoints, sent over CAN tick by tick."""
    cfg = plant.cfg
    ours, theirs = lockstep_pair()
    node_plant = EndEffectorPlant(plant.params, plant.layout, seed=plant.seed)
    node = SimNode(
        theirs,
        node_plant,
        lambda frame: None,
        lockstep=True,
        seed_depths_mm=tuple(cfg.seeds.depths_mm),
    )
    codec = Codec.load()
    link = DriveLink()

    def send(command: tuple[str, dict[str, float]]) -> None:
        ours.send(codec.encode(*command))

    try:
        send(link.start_stage(cfg.insertion.speed_mm_s, cfg.insertion.depth_mm))
        n_ins = plant.depth_mm.size
        for tick, setpoint in enumerate(traj.setpoint_mm):
            send(link.drive(float(setpoint)) if tick < n_ins else link.disable())
            send(("Sync", {"Tick": tick}))
            node.poll()
            while ours.recv(0.0) is not None:
                pass  # the statuses: not read, open loop
        return node_plant.true_tip_mm(), list(node.seed_tips_mm)
    finally:
        ours.shutdown()
        node.close()
