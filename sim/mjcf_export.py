"""A scene's MJCF that the wider MuJoCo ecosystem (``dm_control.mjcf`` among others) loads.

``MjSpec.to_xml`` of a composed scene keeps what attaching sub-specs leaves behind: names and
default classes with ``/`` in them (the ``human/`` and ``exo/`` prefixes) and ``<frame>``
elements (the attachment frames). :func:`portable_mjcf` rewrites that text:

* every ``/`` in a name becomes ``_`` (``human/pelvis`` -> ``human_pelvis``), in the ``name``
  (and default ``class``) attributes and in every attribute that refers to one (``joint=``,
  ``body=``, ``site=``, ``class=``, ``childclass=``, ``objname=``, ``target=``, ...); an
  attribute is renamed only when its whole value is a known name, and file paths (``file*=``,
  ``*dir=``) are never touched;
* every ``<frame>`` is flattened: its position and orientation are composed into each child's
  (bodies, geoms, sites, cameras, lights, nested frames; a geom's ``fromto``, a light's ``dir``),
  its ``childclass`` given to the children that name none, and the children moved up in its
  place;
* keyframes (``name -> qpos``, optionally ``qvel`` and ``ctrl``) are added under ``<keyframe>``.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np

from exolift.errors import InvalidInputError

#: Elements whose pose a frame moves (everything else inside a frame is an error).
_POSED = ("body", "geom", "site", "camera", "light", "frame", "joint")
_ORIENTATIONS = ("quat", "axisangle", "euler", "xyaxes", "zaxis")


def _is_path_attr(attr: str) -> bool:
    return attr.startswith("file") or attr.endswith("dir")


def _floats(text: str) -> np.ndarray:
    return np.array([float(v) for v in text.split()], dtype=float)


def _fmt(values) -> str:
    return " ".join(repr(float(v)) if not float(v).is_integer() else str(int(v)) for v in values)


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def _quat_rot(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    return r @ v


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    return np.array([math.cos(angle / 2), *(math.sin(angle / 2) * axis)])


def _mat_quat(r: np.ndarray) -> np.ndarray:
    """Quaternion of a rotation matrix (columns: the rotated frame's axes)."""
    t = np.trace(r)
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = np.array(q)
    return q / np.linalg.norm(q)


class _Compiler:
    """The angle unit and Euler sequence the orientations are written in."""

    def __init__(self, root: ET.Element) -> None:
        c = root.find("compiler")
        angle = c.get("angle", "degree") if c is not None else "degree"
        self.scale = 1.0 if angle == "radian" else math.pi / 180.0
        self.eulerseq = c.get("eulerseq", "xyz") if c is not None else "xyz"

    def take_quat(self, el: ET.Element) -> np.ndarray:
        """The element's orientation as a unit quaternion; its orientation attribute removed."""
        given = [a for a in _ORIENTATIONS if a in el.attrib]
        if len(given) > 1:
            raise InvalidInputError(f"<{el.tag}> has several orientations: {', '.join(given)}")
        if not given:
            return np.array([1.0, 0.0, 0.0, 0.0])
        attr = given[0]
        v = _floats(el.attrib.pop(attr))
        if attr == "quat":
            q = v
        elif attr == "axisangle":
            q = _axis_angle(v[:3], v[3] * self.scale)
        elif attr == "euler":
            q = np.array([1.0, 0.0, 0.0, 0.0])
            for ch, a in zip(self.eulerseq, v * self.scale, strict=True):
                axis = np.eye(3)["xyz".index(ch.lower())]
                r = _axis_angle(axis, a)
                # lower case: rotations about the moving axes; upper case: the fixed ones
                q = _quat_mul(q, r) if ch.islower() else _quat_mul(r, q)
        elif attr == "xyaxes":
            x = v[:3] / np.linalg.norm(v[:3])
            y = v[3:6] - x * (x @ v[3:6])
            y /= np.linalg.norm(y)
            q = _mat_quat(np.column_stack([x, y, np.cross(x, y)]))
        else:  # zaxis: the smallest rotation that takes z to it
            z = v / np.linalg.norm(v)
            axis = np.cross([0.0, 0.0, 1.0], z)
            s = np.linalg.norm(axis)
            angle = math.atan2(s, z[2])
            q = _axis_angle(axis, angle) if s > 1e-12 else np.array([1.0, 0.0, 0.0, 0.0])
            if s <= 1e-12 and z[2] < 0:
                q = np.array([0.0, 1.0, 0.0, 0.0])
        return q / np.linalg.norm(q)


def _flatten_frame(parent: ET.Element, frame: ET.Element, comp: _Compiler) -> None:
    """Compose ``frame``'s pose into its children and put them in its place in ``parent``."""
    extra = set(frame.attrib) - {"pos", "name", "childclass", *_ORIENTATIONS}
    if extra:
        raise InvalidInputError(f"cannot flatten a <frame> with {', '.join(sorted(extra))}")
    p_f = _floats(frame.get("pos", "0 0 0"))
    q_f = comp.take_quat(frame)
    childclass = frame.get("childclass")
    identity = np.allclose(q_f, [1.0, 0.0, 0.0, 0.0]) and not p_f.any()
    index = list(parent).index(frame)
    parent.remove(frame)
    for k, child in enumerate(list(frame)):
        if child.tag not in _POSED:
            raise InvalidInputError(f"cannot flatten a <frame> holding a <{child.tag}>")
        cls = "childclass" if child.tag in ("body", "frame") else "class"
        if childclass is not None and cls not in child.attrib:
            child.set(cls, childclass)
        if not identity:
            if child.tag == "joint":  # a joint's pos and axis are in its body's frame
                for attr in ("pos", "axis"):
                    if attr in child.attrib:
                        v = _floats(child.get(attr))
                        off = p_f if attr == "pos" else 0.0
                        child.set(attr, _fmt(off + _quat_rot(q_f, v)))
            elif child.tag == "geom" and "fromto" in child.attrib:
                ft = _floats(child.get("fromto"))
                a, b = p_f + _quat_rot(q_f, ft[:3]), p_f + _quat_rot(q_f, ft[3:])
                child.set("fromto", _fmt([*a, *b]))
            else:
                p_c = _floats(child.get("pos", "0 0 0"))
                child.set("pos", _fmt(p_f + _quat_rot(q_f, p_c)))
                if child.tag == "light":
                    if "dir" in child.attrib:
                        child.set("dir", _fmt(_quat_rot(q_f, _floats(child.get("dir")))))
                    elif not np.allclose(q_f, [1.0, 0.0, 0.0, 0.0]):
                        child.set("dir", _fmt(_quat_rot(q_f, np.array([0.0, 0.0, -1.0]))))
                else:
                    q = _quat_mul(q_f, comp.take_quat(child))
                    if not np.allclose(q, [1.0, 0.0, 0.0, 0.0]):
                        child.set("quat", _fmt(q))
        parent.insert(index + k, child)


def flatten_frames(root: ET.Element) -> None:
    """Remove every ``<frame>`` of the tree, composing its pose into its children."""
    comp = _Compiler(root)
    while True:
        found = next(
            ((p, c) for p in root.iter() for c in p if c.tag == "frame"),
            None,
        )
        if found is None:
            return
        _flatten_frame(*found, comp)


def rename(root: ET.Element, old: str = "/", new: str = "_") -> dict[str, str]:
    """Replace ``old`` by ``new`` in every name and every reference to one; returns the map."""
    names = {
        v
        for el in root.iter()
        for attr, v in el.attrib.items()
        if attr == "name" or (el.tag == "default" and attr == "class")
    }
    mapping = {n: n.replace(old, new) for n in names if old in n}
    taken = names - set(mapping)
    clash = sorted(n for n in mapping.values() if n in taken)
    if clash or len(set(mapping.values())) != len(mapping):
        raise InvalidInputError(f"renaming would make names collide: {', '.join(clash[:5])}")
    for el in root.iter():
        for attr, v in el.attrib.items():
            if not _is_path_attr(attr) and v in mapping:
                el.set(attr, mapping[v])
    return mapping


def add_keyframes(root: ET.Element, keys: dict[str, dict[str, np.ndarray]]) -> None:
    """Add ``<key>`` elements: ``{name: {"qpos": ..., "qvel": ..., "ctrl": ...}}``."""
    keyframe = root.find("keyframe")
    if keyframe is None:
        keyframe = ET.SubElement(root, "keyframe")
    for name, values in keys.items():
        key = ET.SubElement(keyframe, "key", name=name)
        for attr in ("time", "qpos", "qvel", "act", "mpos", "mquat", "ctrl"):
            if attr in values:
                v = np.atleast_1d(np.asarray(values[attr], dtype=float))
                key.set(attr, " ".join(repr(float(x)) for x in v))


#: Numbers ``to_xml`` rounds that :func:`restore_precision` writes again from the spec.
_PRECISE = {
    "body": ("pos", "quat"),
    "geom": ("pos", "quat", "size", "mass", "fromto"),
    "site": ("pos", "quat", "size"),
    "joint": ("pos", "axis", "range"),
    "camera": ("pos", "quat"),
}
_INERTIAL = {"pos": "ipos", "quat": "iquat", "mass": "mass", "diaginertia": "inertia"}


def restore_precision(root: ET.Element, spec) -> None:
    """Write the poses, sizes and masses of named elements at full precision from ``spec``.

    ``MjSpec.to_xml`` rounds numbers to about six digits (a box of 5 kg weighs 5.0000008 kg
    when reloaded); a number is replaced only where the spec's value rounds to the written one.
    """
    finders = {tag: getattr(spec, tag) for tag in _PRECISE}

    def put(el: ET.Element, attr: str, value) -> None:
        old = _floats(el.get(attr))
        new = np.atleast_1d(np.asarray(value, dtype=float)).ravel()[: len(old)]
        if len(new) == len(old) and np.allclose(new, old, rtol=1e-5, atol=1e-6):
            el.set(attr, " ".join(repr(float(v)) for v in new))

    for el in root.iter():
        name = el.get("name")
        if el.tag not in _PRECISE or not name:
            continue
        obj = finders[el.tag](name)
        if obj is None:
            continue
        for attr in _PRECISE[el.tag]:
            if attr in el.attrib and hasattr(obj, attr):
                put(el, attr, getattr(obj, attr))
        inertial = el.find("inertial") if el.tag == "body" else None
        if inertial is not None:
            for attr, field in _INERTIAL.items():
                if attr in inertial.attrib:
                    put(inertial, attr, getattr(obj, field))
    # frames have no names (and the text leaves out empty ones): each takes the pose of the
    # first spec frame that rounds to it
    for el in root.iter("frame"):
        pos = _floats(el.get("pos", "0 0 0"))
        quat = _floats(el.get("quat", "1 0 0 0"))
        for frame in spec.frames:
            if np.allclose(frame.pos, pos, rtol=1e-5, atol=1e-6) and np.allclose(
                frame.quat, quat, rtol=1e-5, atol=1e-6
            ):
                for attr in ("pos", "quat"):
                    if attr in el.attrib:
                        put(el, attr, getattr(frame, attr))
                break


def portable_mjcf(xml: str, keys: dict[str, dict[str, np.ndarray]] | None = None, spec=None) -> str:
    """``xml`` with names free of ``/``, no ``<frame>`` and the given keyframes (``spec``: the
    spec ``xml`` was written from, to restore the precision of its numbers)."""
    root = ET.fromstring(xml)
    if spec is not None:
        restore_precision(root, spec)
    flatten_frames(root)
    rename(root)
    if keys:
        add_keyframes(root, keys)
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="unicode") + "\n"
