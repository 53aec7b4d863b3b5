"""What a CommonRoad XML document goes through before commonroad-io reads it (commonroad.py):
the file is read (plain or gzip) and parsed; every field the loader relies on is checked, so
that a malformed file is refused naming the file, the element and the field (`_Check`); 2017a /
2018a documents are converted in memory to the 2018b layout, lanelet bounds with unequal point
counts are resampled, and planning problems and the location are removed
(`_checked_document`); `_open` then hands the checked tree to commonroad-io's XMLFileReader.
"""
from __future__ import annotations

import gzip
import logging
import math
import zlib
from xml.etree import ElementTree

import numpy as np

from opted_sim.scenes.model import SceneFormatError

SIM_DT = 0.1
_READER_VERSIONS = ('2018b', '2020a')
_CONVERTED_VERSIONS = ('2017a', '2018a')     # time in seconds, no initialState


# --------------------------------------------------------------------------------------------
# Document checks and conversion (before commonroad-io)


class _Check:
    """Field access on the XML tree that names the file, the element and the field on failure."""

    def __init__(self, path: str):
        self.path = path

    def fail(self, where: str, message: str):
        raise SceneFormatError(f'{self.path}: {where}: {message}')

    def child(self, node, tag: str, where: str):
        found = node.find(tag)
        if found is None:
            self.fail(where, f"missing field '{tag}'")
        return found

    def number(self, node, tag: str, where: str) -> float:
        """The float of `<tag>` (or of `<tag><exact>`); intervals are refused."""
        found = self.child(node, tag, where)
        if len(found):
            exact = found.find('exact')
            if exact is None:
                self.fail(where, f"field '{tag}' must hold an exact value (got "
                                 f"{', '.join(c.tag for c in found)})")
            found = exact
        return self.parse(found.text, tag, where)

    def parse(self, text, tag: str, where: str) -> float:
        try:
            value = float(text)
        except (TypeError, ValueError):
            self.fail(where, f"field '{tag}' is not a number: {text!r}")
        if not math.isfinite(value):
            self.fail(where, f"field '{tag}' is not finite: {text!r}")
        return value

    def point(self, node, where: str) -> tuple[float, float]:
        return self.number(node, 'x', where), self.number(node, 'y', where)

    def attribute(self, node, name: str, where: str) -> str:
        value = node.get(name)
        if value is None:
            self.fail(where, f"missing attribute '{name}'")
        return value

    def integer_id(self, node, where: str) -> int:
        text = self.attribute(node, 'id', where)
        try:
            return int(text)
        except ValueError:
            self.fail(where, f"attribute 'id' is not an integer: {text!r}")


def _read_document(path: str) -> ElementTree.Element:
    try:
        with open(path, 'rb') as f:
            data = f.read()
        if data[:2] == b'\x1f\x8b':
            data = gzip.decompress(data)
    except (OSError, EOFError, zlib.error) as exc:
        raise SceneFormatError(f'{path}: not a readable (gzipped) CommonRoad XML file: {exc}'
                               ) from exc
    try:
        root = ElementTree.fromstring(data)
    except ElementTree.ParseError as exc:
        raise SceneFormatError(f'{path}: not well-formed XML: {exc}') from exc
    if root.tag != 'commonRoad':
        raise SceneFormatError(f"{path}: root element is <{root.tag}>, expected <commonRoad>")
    return root


def _arc_parameter(points: np.ndarray) -> np.ndarray:
    arc = np.r_[0.0, np.cumsum(np.hypot(*np.diff(points, axis=0).T))]
    return arc / arc[-1] if arc[-1] > 0 else np.linspace(0.0, 1.0, len(points))


def _resample(points: np.ndarray, at: np.ndarray) -> np.ndarray:
    u = _arc_parameter(points)
    return np.stack([np.interp(at, u, points[:, 0]), np.interp(at, u, points[:, 1])], 1)


def _set_bound_points(bound, points: np.ndarray):
    others = [c for c in bound if c.tag != 'point']
    for c in list(bound):
        bound.remove(c)
    for x, y in points:
        p = ElementTree.SubElement(bound, 'point')
        ElementTree.SubElement(p, 'x').text = repr(float(x))
        ElementTree.SubElement(p, 'y').text = repr(float(y))
    bound.extend(others)


def _check_lanelets(check: _Check, root) -> None:
    """Every lanelet has an id and two bounds of >= 2 points; unequal point counts resampled."""
    seen = set()
    for node in root.findall('lanelet'):
        lid = check.integer_id(node, 'lanelet')
        where = f'lanelet {lid}'
        if lid in seen:
            check.fail(where, "attribute 'id' is not unique")
        seen.add(lid)
        bounds = []
        for side in ('leftBound', 'rightBound'):
            bound = check.child(node, side, where)
            points = bound.findall('point')
            if len(points) < 2:
                check.fail(f'{where}: {side}', f"field 'point' has {len(points)} entries, "
                                               'expected at least 2')
            bounds.append(np.array([check.point(p, f'{where}: {side}: point {k}')
                                    for k, p in enumerate(points)], np.float64))
        left, right = bounds
        if len(left) != len(right):
            at = np.unique(np.r_[_arc_parameter(left), _arc_parameter(right)])
            at = at[np.r_[True, np.diff(at) > 1e-9]]
            _set_bound_points(node.find('leftBound'), _resample(left, at))
            _set_bound_points(node.find('rightBound'), _resample(right, at))
        for ref_tag in ('predecessor', 'successor'):
            for ref in node.findall(ref_tag):
                check.attribute(ref, 'ref', f'{where}: {ref_tag}')
        for ref_tag in ('adjacentLeft', 'adjacentRight'):
            ref = node.find(ref_tag)
            if ref is not None:
                check.attribute(ref, 'ref', f'{where}: {ref_tag}')
                check.attribute(ref, 'drivingDir', f'{where}: {ref_tag}')


def _obstacle_nodes(root, version: str) -> list[tuple[str, object, bool]]:
    """(element name, node, dynamic) of every obstacle the reader will read."""
    if version == '2020a':
        return ([('staticObstacle', o, False) for o in root.findall('staticObstacle')]
                + [('dynamicObstacle', o, True) for o in root.findall('dynamicObstacle')])
    out = []
    for o in root.findall('obstacle'):
        role = o.find('role')
        out.append(('obstacle', o, role is not None and role.text == 'dynamic'))
    return out


def _check_state(check: _Check, state, where: str, seconds: bool, dt: float) -> int:
    position = check.child(state, 'position', where)
    if position.find('point') is None:
        check.fail(where, "field 'position' must hold a point (shapes and lanelet references "
                          'are not a recorded trajectory)')
    check.point(position.find('point'), f'{where}: position')
    check.number(state, 'orientation', where)
    if state.find('velocity') is not None:
        check.number(state, 'velocity', where)
    time = check.number(state, 'time', where)
    if seconds:
        step = round(time / dt)
        if abs(step * dt - time) > 1e-3 * dt:
            check.fail(where, f"field 'time' ({time} s) is not on the {dt} s grid")
        state.find('time').find('exact').text = str(step)
        return step
    if time != int(time):
        check.fail(where, f"field 'time' must be an integer time step, got {time}")
    return int(time)


def _check_obstacles(check: _Check, root, version: str, dt: float) -> None:
    seconds = version in _CONVERTED_VERSIONS
    seen = set()
    for tag, node, dynamic in _obstacle_nodes(root, version):
        oid = check.integer_id(node, tag)
        where = f'{tag} {oid}'
        if oid in seen:
            check.fail(where, "attribute 'id' is not unique")
        seen.add(oid)
        if tag == 'obstacle' and node.find('role') is None:
            check.fail(where, "missing field 'role'")
        check.child(node, 'type', where)
        shape = check.child(node, 'shape', where)
        kinds = [c for c in shape]
        if len(kinds) != 1:
            check.fail(f'{where}: shape', f'expected one shape, got {len(kinds)}')
        kind = kinds[0]
        if kind.tag == 'rectangle':
            for key in ('length', 'width'):
                if check.number(kind, key, f'{where}: shape: rectangle') <= 0:
                    check.fail(f'{where}: shape: rectangle', f"field '{key}' must be positive")
        elif kind.tag == 'circle':
            if check.number(kind, 'radius', f'{where}: shape: circle') <= 0:
                check.fail(f'{where}: shape: circle', "field 'radius' must be positive")
        elif kind.tag == 'polygon':
            if len(kind.findall('point')) < 3:
                check.fail(f'{where}: shape: polygon', "field 'point' needs at least 3 entries")
        else:
            check.fail(f'{where}: shape', f"unsupported shape '{kind.tag}' (rectangle, circle "
                                          'or polygon)')
        trajectory = node.find('trajectory')
        states = trajectory.findall('state') if trajectory is not None else []
        initial = node.find('initialState')
        if seconds and initial is None:
            # 2017a / 2018a: the first trajectory state is the initial one.
            if not states:
                check.fail(where, "missing field 'trajectory' (or 'initialState')")
            initial = states.pop(0)
            trajectory.remove(initial)
            initial.tag = 'initialState'
            node.insert(list(node).index(trajectory), initial)
            if not states:
                node.remove(trajectory)
        if initial is None:
            check.fail(where, "missing field 'initialState'")
        if not dynamic:
            check.point(check.child(check.child(initial, 'position', f'{where}: initialState'),
                                    'point', f'{where}: initialState: position'),
                        f'{where}: initialState: position')
            check.number(initial, 'orientation', f'{where}: initialState')
            if initial.find('time') is not None:
                _check_state(check, initial, f'{where}: initialState', seconds, dt)
            continue
        previous = _check_state(check, initial, f'{where}: initialState', seconds, dt)
        for k, state in enumerate(states):
            step = _check_state(check, state, f'{where}: trajectory: state {k}', seconds, dt)
            if step != previous + 1:
                check.fail(f'{where}: trajectory: state {k}',
                           f"field 'time' is step {step}, expected {previous + 1} (states must "
                           'follow each other step by step)')
            previous = step
        if trajectory is not None and not states:
            node.remove(trajectory)


def _checked_document(path: str):
    """The parsed, checked and (for 2017a / 2018a) converted document, its version and dt."""
    check = _Check(path)
    root = _read_document(path)
    version = check.attribute(root, 'commonRoadVersion', 'commonRoad')
    if version not in _READER_VERSIONS + _CONVERTED_VERSIONS:
        check.fail('commonRoad', f"attribute 'commonRoadVersion' is '{version}', expected one "
                                 f"of {', '.join(_CONVERTED_VERSIONS + _READER_VERSIONS)}")
    dt = check.parse(check.attribute(root, 'timeStepSize', 'commonRoad'), 'timeStepSize',
                     'commonRoad')
    if abs(dt - SIM_DT) > 1e-9:
        check.fail('commonRoad', f"attribute 'timeStepSize' is {dt} s, expected {SIM_DT} s "
                                 '(the simulator steps and replays logs at 10 Hz)')
    check.attribute(root, 'benchmarkID', 'commonRoad')
    _check_lanelets(check, root)
    _check_obstacles(check, root, version, dt)
    # Unused here, and where malformed they would stop the reader: planning problems (their ego
    # has no trajectory) and the location (GPS, weather).
    for node in root.findall('planningProblem') + root.findall('location'):
        root.remove(node)
    if version == '2020a' and root.find('scenarioTags') is None:
        ElementTree.SubElement(root, 'scenarioTags')       # the 2020a reader expects one
    if version in _CONVERTED_VERSIONS:
        root.set('commonRoadVersion', '2018b')
    if root.get('commonRoadVersion') == '2018b' and root.get('tags') is None:
        root.set('tags', '')          # the reader splits it unconditionally
    return root, version, dt


def _open(path: str, root):
    """commonroad-io's Scenario of a checked document."""
    from commonroad.common.reader.file_reader_xml import XMLFileReader

    class _TreeReader(XMLFileReader):
        """XMLFileReader on an already parsed (and checked) tree."""

        def _parse_file(self):
            self._tree = ElementTree.ElementTree(root)

    reader_log = logging.getLogger('commonroad')
    level = reader_log.level
    reader_log.setLevel(logging.ERROR)   # 2020a intersections: one deprecation line per turn
    try:
        scenario, _ = _TreeReader(path).open()
    except SceneFormatError:
        raise
    except Exception as exc:       # noqa: BLE001 - the reader raises bare exceptions
        raise SceneFormatError(f'{path}: commonroad-io cannot read it: '
                               f'{type(exc).__name__}: {exc}') from exc
    finally:
        reader_log.setLevel(level)
    return scenario
