"""Where a surface sits: local frames, decentres, tilts and coordinate breaks (issue 19).

A sequential system is a chain of local frames. Each frame is an origin ``o`` (mm, global
coordinates) and a rotation ``R`` (3 × 3, its columns the local x, y, z axes in global
coordinates); a point with local coordinates ``q`` is at ``o + R q``. The first surface's
frame is the global one (vertex at the origin, axis +z). Walking the chain, surface ``i``:

1. applies its ``frame_before`` (a :class:`Frame`): the surface is defined in the new frame,
   its vertex at the origin and its axis along the new +z;
2. applies its ``frame_after`` (a :class:`Frame`, or ``"reverse"``: the exact inverse of
   ``frame_before``, Zemax's "reverse" mode);
3. moves the origin by its ``thickness`` along the current +z (negative after a mirror, as
   Zemax and CODE V write it: a mirror flips no axis, light just travels toward −z).

A coordinate break (Zemax ``COORDBRK``) is a surface that only does steps 1 and 3.

One :class:`Frame` (Zemax's coordinate-break and surface tilt/decentre conventions, OpticStudio
manual, "Coordinate Break"): with order flag 0 the frame is decentred by (dx, dy) in the current
frame, then tilted about the (new) x axis by ``tilt_x``, then about the resulting y axis by
``tilt_y``, then about the resulting z axis by ``tilt_z`` (degrees, right-handed); order 1 tilts
about z, then y, then x, then decentres in the tilted frame, which exactly undoes order 0 with
all values negated (:meth:`Frame.inverse`)::

    order 0:  R' = R · Rx(α) Ry(β) Rz(γ),   o' = o + R (dx, dy, 0)
    order 1:  R' = R · Rz(γ) Ry(β) Rx(α),   o' = o + R' (dx, dy, 0)

with ``Rx(α) = [[1, 0, 0], [0, cos α, −sin α], [0, sin α, cos α]]`` (and likewise Ry, Rz).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import torch
from torch import Tensor

__all__ = ["Frame", "rotation_matrix", "axis_rotation", "Placement"]


def axis_rotation(axis: str, degrees: float | Tensor) -> Tensor:
    """The right-handed rotation by ``degrees`` about the coordinate ``axis`` ("x", "y" or "z"), float64 3 × 3.

    ``degrees`` may be a 0-dim float tensor: the matrix then carries its gradient."""
    if isinstance(degrees, Tensor):
        if axis not in ("x", "y", "z"):
            raise ValueError(f"axis must be 'x', 'y' or 'z', got {axis!r}")
        a_t = torch.deg2rad(degrees.to(torch.float64))
        ct, st, one, zero = torch.cos(a_t), torch.sin(a_t), torch.ones_like(a_t), torch.zeros_like(a_t)
        rows = {"x": ((one, zero, zero), (zero, ct, -st), (zero, st, ct)),
                "y": ((ct, zero, st), (zero, one, zero), (-st, zero, ct)),
                "z": ((ct, -st, zero), (st, ct, zero), (zero, zero, one))}[axis]
        return torch.stack([torch.stack(r) for r in rows])
    a = math.radians(float(degrees))
    c, s = math.cos(a), math.sin(a)
    if degrees % 90 == 0:  # exact quarter turns: no 6e-17 residues in the fold-mirror closed forms
        q = int(round(degrees / 90)) % 4
        c, s = (1.0, 0.0, -1.0, 0.0)[q], (0.0, 1.0, 0.0, -1.0)[q]
    if axis == "x":
        m = [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]
    elif axis == "y":
        m = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    elif axis == "z":
        m = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    else:
        raise ValueError(f"axis must be 'x', 'y' or 'z', got {axis!r}")
    return torch.tensor(m, dtype=torch.float64)


def rotation_matrix(tilt_x: float | Tensor = 0.0, tilt_y: float | Tensor = 0.0, tilt_z: float | Tensor = 0.0,
                    order: int = 0) -> Tensor:
    """``Rx Ry Rz`` (order 0) or ``Rz Ry Rx`` (order 1) of the tilts in degrees (module docstring)."""
    if order not in (0, 1):
        raise ValueError(f"order must be 0 (decentre, then tilt x, y, z) or 1 (tilt z, y, x, then decentre), "
                         f"got {order!r}")
    rx, ry, rz = axis_rotation("x", tilt_x), axis_rotation("y", tilt_y), axis_rotation("z", tilt_z)
    return rx @ ry @ rz if order == 0 else rz @ ry @ rx


@dataclass(frozen=True)
class Frame:
    """One change of coordinates: a decentre (mm) and tilts (degrees), in Zemax's order convention.

    Parameters
    ----------
    decenter_x, decenter_y : float or 0-dim Tensor
        Decentre of the new frame's origin along the current x and y axes (mm).
    tilt_x, tilt_y, tilt_z : float or 0-dim Tensor
        Right-handed rotations (degrees) about the x, y, z axes, in the order of ``order``.
        A float tensor (e.g. with ``requires_grad``) is kept as a float64 tensor, and the frame
        chain, the general system and the rays of :func:`svblur.lenses.trace_general_rays` carry
        its gradient.
    order : int
        0: decentre, then tilt about x, y, z; 1: tilt about z, y, x, then decentre (Zemax's
        order flag, ``PARM 6`` of a ``COORDBRK``).

    Raises
    ------
    ValueError
        A non-finite value, or an order other than 0 or 1.
    """

    decenter_x: float | Tensor = 0.0
    decenter_y: float | Tensor = 0.0
    tilt_x: float | Tensor = 0.0
    tilt_y: float | Tensor = 0.0
    tilt_z: float | Tensor = 0.0
    order: int = 0

    def __post_init__(self) -> None:
        for f in fields(self)[:5]:
            v = getattr(self, f.name)
            if isinstance(v, Tensor):
                if v.numel() != 1 or not v.is_floating_point() or not bool(torch.isfinite(v.detach()).all()):
                    raise ValueError(f"Frame.{f.name} must be a finite number or a one-element float tensor, got {v!r}")
                object.__setattr__(self, f.name, v.reshape(()).to(torch.float64))
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
                raise ValueError(f"Frame.{f.name} must be a finite number, got {v!r}")
            object.__setattr__(self, f.name, float(v))
        if self.order not in (0, 1) or isinstance(self.order, bool):
            raise ValueError(
                f"Frame.order must be 0 (decentre then tilt) or 1 (tilt then decentre), got {self.order!r}"
            )

    @property
    def is_identity(self) -> bool:
        """No decentre and no tilt (a value that carries a gradient never counts as zero)."""
        vals = (self.decenter_x, self.decenter_y, self.tilt_x, self.tilt_y, self.tilt_z)
        if any(isinstance(v, Tensor) and v.requires_grad for v in vals):
            return False
        return not any(float(v) != 0 for v in vals)

    @property
    def matrix(self) -> Tensor:
        """The rotation of this frame relative to the one it is applied in (3 × 3 float64)."""
        return rotation_matrix(self.tilt_x, self.tilt_y, self.tilt_z, self.order)

    def inverse(self) -> Frame:
        """The frame change that exactly undoes this one (order flipped, every value negated)."""
        return Frame(-self.decenter_x, -self.decenter_y, -self.tilt_x, -self.tilt_y, -self.tilt_z, 1 - self.order)

    def apply(self, origin: Tensor, rotation: Tensor) -> tuple[Tensor, Tensor]:
        """The new frame ``(o', R')`` of this change applied in the frame ``(origin [3], rotation [3, 3])``."""
        zero = torch.zeros((), dtype=torch.float64, device=origin.device)
        d = torch.stack([torch.as_tensor(v, dtype=torch.float64).to(origin.device)
                         for v in (self.decenter_x, self.decenter_y)] + [zero])
        rot = rotation @ self.matrix.to(rotation.device)
        if self.order == 0:
            return origin + rotation @ d, rot
        return origin + rot @ d, rot

    def to_dict(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        return {k: (float(v) if isinstance(v, Tensor) else v) for k, v in out.items() if float(v) != 0}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Frame:
        return cls(**d)


@dataclass(frozen=True)
class Placement:
    """The global frame of each surface of a sequential system, and of its image plane.

    Attributes
    ----------
    origins : Tensor [N, 3]
        Vertex of surface i (mm, global).
    rotations : Tensor [N, 3, 3]
        Local axes of surface i (columns) in global coordinates.
    image_origin : Tensor [3]
        The image plane's centre (where the last thickness ends).
    image_rotation : Tensor [3, 3]
        The image plane's axes; the plane is normal to its third column.
    """

    origins: Tensor
    rotations: Tensor
    image_origin: Tensor
    image_rotation: Tensor


def place_surfaces(
    thickness: Tensor, before: list[Frame | None], after: list[Frame | str | None]
) -> Placement:
    """Walk the chain of frames (module docstring) for surfaces with these thicknesses ``[N]``."""
    o = torch.zeros(3, dtype=torch.float64, device=thickness.device)
    r = torch.eye(3, dtype=torch.float64, device=thickness.device)
    origins, rotations = [], []
    for i in range(thickness.shape[-1]):
        fb, fa = before[i], after[i]
        if fb is not None:
            o, r = fb.apply(o, r)
        origins.append(o)
        rotations.append(r)
        if isinstance(fa, str):
            if fb is not None:
                o, r = fb.inverse().apply(o, r)
        elif fa is not None:
            o, r = fa.apply(o, r)
        o = o + thickness[..., i] * r[:, 2]
    return Placement(torch.stack(origins), torch.stack(rotations), o, r)
