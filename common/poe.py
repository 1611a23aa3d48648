"""The paper's product of exponentials (eq. 1-5), in plain numpy: the test oracle.

The loop uses Pinocchio (``common.kinematics``). This module re-derives the same kinematics
the way the paper writes them, from the URDF's joint axes at the home configuration, so
that tests can check Pinocchio's frames and Jacobian conventions against the paper:

    g_SB(q) = exp(xi_1 q_1) ... exp(xi_5 q_5) g_SB(0)                      (eq. 1)
    J_SB(q) = [xi_1^+ ... xi_5^+],  xi_i^+ = Ad^-1_(exp(xi_i q_i)...exp(xi_5 q_5) g_SB(0)) xi_i

Twists are (v, omega), linear part first, as in Murray, Li and Sastry.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix of a 3-vector."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def rotation_exp(w: np.ndarray, theta: float) -> np.ndarray:
    """Rodrigues' formula for a unit axis ``w`` and angle ``theta`` (rad)."""
    W = hat(w)
    return np.eye(3) + np.sin(theta) * W + (1.0 - np.cos(theta)) * (W @ W)


def twist_exp(xi: np.ndarray, theta: float) -> np.ndarray:
    """exp(xi^ theta) in SE(3) for a unit twist (prismatic: |w| = 0; revolute: |w| = 1)."""
    v, w = xi[:3], xi[3:]
    g = np.eye(4)
    if np.linalg.norm(w) < 1e-12:
        g[:3, 3] = v * theta
        return g
    R = rotation_exp(w, theta)
    g[:3, :3] = R
    g[:3, 3] = (np.eye(3) - R) @ np.cross(w, v) + np.outer(w, w) @ v * theta
    return g


def adjoint(g: np.ndarray) -> np.ndarray:
    """Ad_g = [[R, p^ R], [0, R]] (paper, below eq. 5)."""
    R, p = g[:3, :3], g[:3, 3]
    ad = np.zeros((6, 6))
    ad[:3, :3] = R
    ad[:3, 3:] = hat(p) @ R
    ad[3:, 3:] = R
    return ad


def inverse_transform(g: np.ndarray) -> np.ndarray:
    R, p = g[:3, :3], g[:3, 3]
    gi = np.eye(4)
    gi[:3, :3] = R.T
    gi[:3, 3] = -R.T @ p
    return gi


def _rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    r, p, y = rpy
    Rx = rotation_exp(np.array([1.0, 0.0, 0.0]), r)
    Ry = rotation_exp(np.array([0.0, 1.0, 0.0]), p)
    Rz = rotation_exp(np.array([0.0, 0.0, 1.0]), y)
    return Rz @ Ry @ Rx


def _floats(text: str | None, default: str) -> np.ndarray:
    return np.array([float(x) for x in (text or default).split()])


@dataclass(frozen=True)
class PoeModel:
    """Spatial twists of the joints at home and the home poses of the named frames."""

    twists: np.ndarray  # (n, 6), unit twists (v, w) in {S} at q = 0
    home: dict[str, np.ndarray]  # frame name -> g_S,frame(0), 4x4

    def forward(self, q: np.ndarray, frame: str = "handle") -> np.ndarray:
        """g_S,frame(q), eq. 1."""
        g = np.eye(4)
        for xi, theta in zip(self.twists, q):
            g = g @ twist_exp(xi, theta)
        return g @ self.home[frame]

    def body_jacobian(self, q: np.ndarray, frame: str = "handle") -> np.ndarray:
        """J_SB(q), 6 x n, eq. 5: column i is Ad^-1 of the tail product applied to xi_i."""
        n = len(self.twists)
        J = np.zeros((6, n))
        tail = self.home[frame].copy()
        for i in reversed(range(n)):
            tail = twist_exp(self.twists[i], q[i]) @ tail
            J[:, i] = adjoint(inverse_transform(tail)) @ self.twists[i]
        return J


def load_poe(urdf_path: str | Path) -> PoeModel:
    """Read a serial-chain URDF into twists at home (no Pinocchio involved)."""
    root = ET.parse(urdf_path).getroot()
    children = {j.find("parent").get("link"): j for j in root.findall("joint")}
    parents = {j.find("child").get("link") for j in root.findall("joint")}
    base = next(link.get("name") for link in root.findall("link") if link.get("name") not in parents)
    twists: list[np.ndarray] = []
    home: dict[str, np.ndarray] = {base: np.eye(4)}
    g = np.eye(4)
    link = base
    while link in children:
        joint = children[link]
        origin = joint.find("origin")
        xyz = _floats(origin.get("xyz") if origin is not None else None, "0 0 0")
        rpy = _floats(origin.get("rpy") if origin is not None else None, "0 0 0")
        step = np.eye(4)
        step[:3, :3] = _rpy_matrix(rpy)
        step[:3, 3] = xyz
        g = g @ step
        kind = joint.get("type")
        if kind in ("prismatic", "revolute"):
            axis_local = _floats(joint.find("axis").get("xyz"), "1 0 0")
            axis = g[:3, :3] @ (axis_local / np.linalg.norm(axis_local))
            if kind == "prismatic":
                twists.append(np.concatenate([axis, np.zeros(3)]))
            else:
                point = g[:3, 3]
                twists.append(np.concatenate([-np.cross(axis, point), axis]))
        link = joint.find("child").get("link")
        home[link] = g.copy()
    return PoeModel(twists=np.array(twists), home=home)
