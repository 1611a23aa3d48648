"""Simulated sensors: the FBG force-sensing tool and the ATI Nano17 at the handle.

Both read the true contact (``sim.eye.Contact``; the handle sensor through
``tissue_wrench_body``, the tool's reactions as a wrench) and add white Gaussian noise from
a seeded generator.
"""

from __future__ import annotations

import numpy as np

from common.config import SimFbgConfig, SimHandleConfig
from common.readings import FbgReading, WrenchReading
from common.vec import cross3, norm
from sim.eye import Contact


class FbgTool:
    """Sclera force x/y in {B}, tip force and insertion depth, with about 0.5 mN RMS noise."""

    def __init__(self, cfg: SimFbgConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng

    def measure(self, t: float, contact: Contact, R_spatial_body: np.ndarray) -> FbgReading:
        fs_body = R_spatial_body.T @ contact.fs_spatial
        noise = self.rng.standard_normal(4)
        return FbgReading(
            t=t,
            fs_body=fs_body[:2] + self.cfg.force_noise_N * noise[:2],
            ftip=float(norm(contact.ftip_spatial) + self.cfg.tip_force_noise_N * noise[2]),
            depth=float(contact.depth + self.cfg.depth_noise_m * noise[3]),
        )


def tissue_wrench_body(
    contact: Contact, R_spatial_body: np.ndarray, p_spatial_body: np.ndarray, p_spatial_tip: np.ndarray
) -> np.ndarray:
    """The eye's reactions on the tool (sclera at the trocar, retina at the tip) as a wrench at and in {B}."""
    force = -contact.fs_spatial - contact.ftip_spatial
    torque = cross3(contact.sclera_point - p_spatial_body, -contact.fs_spatial) + cross3(
        p_spatial_tip - p_spatial_body, -contact.ftip_spatial
    )
    return np.concatenate([R_spatial_body.T @ force, R_spatial_body.T @ torque])


class HandleSensor:
    """6-axis wrench on the handle at {B}: the hand's wrench plus the tool's reactions.

    The sensor sits between the robot and the handle, so it also feels what the eye does
    to the tool: the reaction of the sclera at the trocar and of the retina at the tip.
    """

    def __init__(self, cfg: SimHandleConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng

    def measure(self, t: float, tissue_wrench_body: np.ndarray, hand_wrench_body: np.ndarray) -> WrenchReading:
        """The reading for the tool's reactions (``tissue_wrench_body``) and the hand's wrench, both at and in {B}."""
        wrench = tissue_wrench_body + hand_wrench_body
        noise = self.rng.standard_normal(6)
        wrench[:3] += self.cfg.force_noise_N * noise[:3]
        wrench[3:] += self.cfg.torque_noise_Nm * noise[3:]
        return WrenchReading(t=t, wrench_body=wrench)
