"""A serial arm from a URDF: checked, built with Pinocchio, packed for the kernels of
:mod:`firmware_py.model.chain`.

:func:`from_xml` (URDF text) and :func:`from_file` return an :class:`Arm`. The text is checked
first (this module's own reading of the XML, so the refusals name the link or joint), then
Pinocchio (``pip install 'firmware_py[urdf]'``) builds the model - it merges links held by fixed
joints into their parent's inertia - and the packed vector ``Arm.P`` is read off Pinocchio's
model. Pinocchio is needed only here, when the arm is loaded: the control loop runs the numba
kernels on ``P``. :func:`pinocchio_model` rebuilds Pinocchio's model for checks.

Refused, each with a named error (all :class:`URDFError`, a :class:`ConfigError`: one line,
exit status 2 at the CLI):

* :class:`URDFSyntaxError`: not XML, no <robot>, a joint without parent/child, a link named
  twice;
* :class:`FloatingBaseError`: a ``floating`` joint (a free-flying base);
* :class:`JointTypeError`: a joint other than revolute, prismatic or fixed (continuous, planar),
  or a ``mimic`` joint;
* :class:`NonSerialError`: several roots, a link with two parents, or moving joints in more than
  one branch (a gripper's fingers: strip them, or fix them);
* :class:`InertiaError`: a link moved by a joint with no <inertial>, a mass that is not finite
  and > 0, or a rotational inertia that is not symmetric positive definite.

Non-standard, optional: ``<fp:armature value="..."/>`` inside a <joint> (namespace
``xmlns:fp="https://firmware-py.invalid/urdf"``) is the joint's reflected rotor inertia
(kg m^2 or kg), added to the mass matrix diagonal; Pinocchio and other tools ignore the element.
<dynamics friction="Fc" damping="Fv"/> is read as the joint's Coulomb and viscous friction (the
plant's; the controllers' nominal model has none).
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import numpy as np

from firmware_py.errors import ConfigError
from firmware_py.model import chain

FP_NS = "https://firmware-py.invalid/urdf"
MOVING = ("revolute", "prismatic")


class URDFError(ConfigError):
    """A URDF the firmware cannot run (base of the named errors below)."""

    def __init__(self, where: str, value, allowed: str):
        super().__init__(f"urdf {where}" if where else "urdf", value, allowed)


class URDFSyntaxError(URDFError):
    pass


class FloatingBaseError(URDFError):
    pass


class JointTypeError(URDFError):
    pass


class NonSerialError(URDFError):
    pass


class InertiaError(URDFError):
    pass


@dataclass(frozen=True)
class Arm:
    """A serial arm: names, limits and the packed kinematics/dynamics vector ``P``.

    ``coulomb``, ``viscous``: the URDF's <dynamics friction/damping> per joint (what a plant may
    use; the nominal model of the controllers carries none). Limits: ``lower``/``upper``
    (rad or m), ``velocity``, ``effort`` (inf where the URDF gives none)."""

    name: str
    joints: tuple
    links: tuple
    tip: str
    P: np.ndarray = field(repr=False)
    lower: np.ndarray = field(repr=False)
    upper: np.ndarray = field(repr=False)
    velocity: np.ndarray = field(repr=False)
    effort: np.ndarray = field(repr=False)
    coulomb: np.ndarray = field(repr=False)
    viscous: np.ndarray = field(repr=False)
    xml: str = field(repr=False, compare=False)

    @property
    def n(self) -> int:
        return len(self.joints)

    def mid_range(self) -> np.ndarray:
        """The middle of every joint's range (0 for an unbounded joint): the default centre pose
        of a user's arm's tip circle."""
        lo, hi = self.lower, self.upper
        return np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (lo + hi), 0.0)


# -- the XML check ---------------------------------------------------------------------------------
def _floats(text, count, where):
    try:
        vals = [float(v) for v in (text or "").split()]
    except ValueError:
        raise URDFSyntaxError(where, text, f"{count} numbers") from None
    if len(vals) != count or not all(math.isfinite(v) for v in vals):
        raise URDFSyntaxError(where, text, f"{count} finite numbers")
    return vals


def _attr_float(el, name, where, default=None):
    v = el.get(name) if el is not None else None
    if v is None:
        if default is None:
            raise URDFSyntaxError(where, None, f"a {name} attribute")
        return default
    return _floats(v, 1, where)[0]


def _check_inertial(link):
    name = link.get("name")
    inertial = link.find("inertial")
    if inertial is None:
        raise InertiaError(f"link {name}", "no <inertial>",
                           "a mass > 0 and a positive definite inertia (the link moves)")
    mass = _attr_float(inertial.find("mass"), "value", f"link {name} mass")
    if not mass > 0:
        raise InertiaError(f"link {name} mass", mass, "a finite number > 0")
    el = inertial.find("inertia")
    if el is None:
        raise InertiaError(f"link {name}", "no <inertia>", "ixx ixy ixz iyy iyz izz")
    k = [_attr_float(el, a, f"link {name} inertia {a}", 0.0 if a[1] != a[2] else None)
         for a in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")]
    inertia = np.array([[k[0], k[1], k[2]], [k[1], k[3], k[4]], [k[2], k[4], k[5]]])
    lam = np.linalg.eigvalsh(inertia)
    if not lam[0] > 0:
        raise InertiaError(f"link {name} inertia", [float(x) for x in k],
                           f"a positive definite matrix (smallest eigenvalue {lam[0]:.3g})")


def _parse(text: str) -> dict:
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise URDFSyntaxError("", str(e), "well-formed XML") from None
    if root.tag != "robot":
        raise URDFSyntaxError("root element", root.tag, "<robot>")
    links = {}
    for link in root.findall("link"):
        name = link.get("name")
        if not name or name in links:
            raise URDFSyntaxError("link name", name, "a unique, non-empty name")
        links[name] = link
    joints, child_of, children = {}, {}, {n: [] for n in links}
    for j in root.findall("joint"):
        name, kind = j.get("name"), j.get("type")
        par, chi = j.find("parent"), j.find("child")
        if not name or par is None or chi is None:
            raise URDFSyntaxError(f"joint {name}", "missing name, parent or child",
                                  "<joint name=...> with <parent link=...> and <child link=...>")
        p, c = par.get("link"), chi.get("link")
        for ln in (p, c):
            if ln not in links:
                raise URDFSyntaxError(f"joint {name} link", ln, "a link defined in the file")
        if kind == "floating":
            raise FloatingBaseError(f"joint {name}", kind, "a fixed base (no floating joint): "
                                    "the firmware controls fixed-base arms")
        if kind not in MOVING + ("fixed",):
            raise JointTypeError(f"joint {name} type", kind,
                                 "revolute, prismatic or fixed (a continuous joint: make it "
                                 "revolute with <limit>)")
        if j.find("mimic") is not None:
            raise JointTypeError(f"joint {name}", "mimic", "independent joints (no <mimic>)")
        if c in child_of:
            raise NonSerialError(f"link {c}", f"parents {child_of[c][1]} and {p}",
                                 "one parent per link (a serial chain)")
        child_of[c] = (name, p)
        children[p].append(c)
        joints[name] = (j, kind, p, c)
    roots = [n for n in links if n not in child_of]
    if len(roots) != 1:
        raise NonSerialError("root", roots, "exactly one root link (one fixed base)")
    return {"root": root, "links": links, "joints": joints, "child_of": child_of,
            "children": children, "base": roots[0]}


def _moving_below(doc, link) -> bool:
    for c in doc["children"][link]:
        if doc["joints"][doc["child_of"][c][0]][1] in MOVING or _moving_below(doc, c):
            return True
    return False


def _check_serial(doc, tip: str | None):
    """The chain of moving joints from the base, the tip link; refuses branches."""
    chain_joints, link = [], doc["base"]
    while True:
        kids = doc["children"][link]
        moving = [c for c in kids if _moving_below(doc, c)
                  or doc["joints"][doc["child_of"][c][0]][1] in MOVING]
        if len(moving) > 1:
            raise NonSerialError(f"link {link}", f"moving branches {sorted(moving)}",
                                 "one moving branch per link (a serial chain: strip a gripper "
                                 "or make its joints fixed)")
        if not moving:
            break
        link = moving[0]
        jname = doc["child_of"][link][0]
        if doc["joints"][jname][1] in MOVING:
            chain_joints.append(jname)
    if not chain_joints:
        raise NonSerialError("joints", 0, "at least one revolute or prismatic joint")
    if tip is None:
        leaves, stack = [], [link]
        while stack:
            ln = stack.pop()
            if doc["children"][ln]:
                stack.extend(doc["children"][ln])
            else:
                leaves.append(ln)
        if len(leaves) != 1:
            raise NonSerialError("tip", sorted(leaves), "one leaf after the last moving joint "
                                 "(or name the tip link)")
        tip = leaves[0]
    elif tip not in doc["links"]:
        raise URDFSyntaxError("tip", tip, "a link of the file")
    return chain_joints, tip


def _check_inertias(doc, chain_joints):
    """Every body a moving joint carries needs a proper inertia: the joint's child link, or,
    when that link is massless, a link fixed to it (Pinocchio merges them)."""
    for jname in chain_joints:
        child = doc["joints"][jname][3]
        link = doc["links"][child]
        fixed_kids = [c for c in doc["children"][child]
                      if doc["joints"][doc["child_of"][c][0]][1] == "fixed"
                      and doc["links"][c].find("inertial") is not None]
        if link.find("inertial") is None and fixed_kids:
            for c in fixed_kids:
                _check_inertial(doc["links"][c])
        else:
            _check_inertial(link)
    for name, link in doc["links"].items():   # any inertia given must be a valid one
        if link.find("inertial") is not None:
            _check_inertial(link)


def _joint_data(doc, chain_joints):
    n = len(chain_joints)
    lower, upper = np.full(n, -np.inf), np.full(n, np.inf)
    vel, eff = np.full(n, np.inf), np.full(n, np.inf)
    kc, kv, arm = np.zeros(n), np.zeros(n), np.zeros(n)
    for i, jname in enumerate(chain_joints):
        j = doc["joints"][jname][0]
        lim = j.find("limit")
        if lim is not None:
            for arr, a in ((lower, "lower"), (upper, "upper"), (vel, "velocity"),
                           (eff, "effort")):
                if lim.get(a) is not None:
                    arr[i] = _attr_float(lim, a, f"joint {jname} limit {a}")
        dyn = j.find("dynamics")
        if dyn is not None:
            kc[i] = _attr_float(dyn, "friction", f"joint {jname} friction", 0.0)
            kv[i] = _attr_float(dyn, "damping", f"joint {jname} damping", 0.0)
        a = j.find(f"{{{FP_NS}}}armature")
        if a is not None:
            arm[i] = _attr_float(a, "value", f"joint {jname} armature")
        for what, v in (("friction", kc[i]), ("damping", kv[i]), ("armature", arm[i])):
            if v < 0:
                raise URDFSyntaxError(f"joint {jname} {what}", v, "a number >= 0")
        if lower[i] > upper[i]:
            raise URDFSyntaxError(f"joint {jname} limit", (lower[i], upper[i]), "lower <= upper")
    return lower, upper, vel, eff, kc, kv, arm


# -- Pinocchio ---------------------------------------------------------------------------------------
def _pin():
    try:
        import pinocchio
    except ImportError:
        raise ConfigError("robot.urdf", "pinocchio is not installed",
                          "pip install 'firmware_py[urdf]' (the pin package) to load a URDF") \
            from None
    return pinocchio


def pinocchio_model(arm: Arm):
    """Pinocchio's model of ``arm`` (armature set), for checks and offline tools."""
    pin = _pin()
    model = pin.buildModelFromXML(arm.xml)
    model.armature = np.array([arm.P[chain.HEAD + chain.BLOCK * i + 26] for i in range(arm.n)])
    return model


def _pack(pin, model, tip_frame, armature) -> np.ndarray:
    n = model.nv
    if model.nq != n or model.njoints != n + 1:
        raise JointTypeError("joints", model.nq, "one coordinate per joint")
    data = model.createData()
    pin.forwardKinematics(model, data, np.zeros(model.nq))
    P = np.zeros(chain.p_size(n))
    P[0] = n
    P[1:4] = model.gravity.linear
    fr = model.frames[tip_frame]
    if fr.parentJoint != n:
        raise NonSerialError("tip", fr.name, "a link carried by the last moving joint")
    P[4:13] = fr.placement.rotation.reshape(-1)
    P[13:16] = fr.placement.translation
    for i in range(n):
        k = i + 1
        if model.parents[k] != i:
            raise NonSerialError(f"joint {model.names[k]}", model.parents[k], "a serial chain")
        b = chain.HEAD + chain.BLOCK * i
        S = np.asarray(data.joints[k].S).reshape(-1)     # [linear; angular], joint frame
        short = model.joints[k].shortname()
        prismatic = "Prismatic" in short or short.startswith("JointModelP")
        axis = S[0:3] if prismatic else S[3:6]
        if abs(np.linalg.norm(axis) - 1.0) > 1e-12 or np.abs(S[3:6] if prismatic else S[0:3]).max() > 0:
            raise JointTypeError(f"joint {model.names[k]}", short, "a revolute or prismatic joint")
        P[b] = 1.0 if prismatic else 0.0
        M = model.jointPlacements[k]
        P[b + 1:b + 10] = M.rotation.reshape(-1)
        P[b + 10:b + 13] = M.translation
        P[b + 13:b + 16] = axis
        Y = model.inertias[k]
        m, c, Ic = float(Y.mass), np.asarray(Y.lever), np.asarray(Y.inertia)
        Io = Ic + m * (c @ c * np.eye(3) - np.outer(c, c))
        P[b + 16] = m
        P[b + 17:b + 20] = m * c
        P[b + 20:b + 26] = (Io[0, 0], Io[0, 1], Io[0, 2], Io[1, 1], Io[1, 2], Io[2, 2])
        P[b + 26] = armature[i]
    return P


def from_xml(text: str, tip: str | None = None) -> Arm:
    """Check and build a serial arm from URDF text (see the module doc for what is refused).
    ``tip``: the link whose frame is the tool point (default: the one leaf of the chain)."""
    doc = _parse(text)
    chain_joints, tip = _check_serial(doc, tip)
    _check_inertias(doc, chain_joints)
    lower, upper, vel, eff, kc, kv, arm = _joint_data(doc, chain_joints)
    pin = _pin()
    try:
        model = pin.buildModelFromXML(text)
    except (RuntimeError, ValueError) as e:
        raise URDFSyntaxError("", str(e).splitlines()[0][:200], "a URDF Pinocchio reads") from None
    names = tuple(model.names[1:])
    if names != tuple(chain_joints):
        raise NonSerialError("joints", list(names), f"the serial chain {chain_joints}")
    if not model.existFrame(tip):
        raise URDFSyntaxError("tip", tip, "a link of the file")
    P = _pack(pin, model, model.getFrameId(tip), arm)
    P.flags.writeable = False
    for a in (lower, upper, vel, eff, kc, kv):
        a.flags.writeable = False
    links = tuple(doc["joints"][j][3] for j in chain_joints)
    return Arm(doc["root"].get("name", "arm"), tuple(chain_joints), links, tip, P, lower, upper,
               vel, eff, kc, kv, text)


def from_file(path, tip: str | None = None) -> Arm:
    """:func:`from_xml` of a file (a path that cannot be read is a ConfigError too)."""
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except OSError as e:
        raise ConfigError("robot.urdf", str(path), f"a readable URDF file ({e.strerror})") \
            from None
    return from_xml(text, tip)
