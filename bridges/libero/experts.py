"""Scripted experts for the LIBERO suites, reading privileged state only.

Each expert sees an ExpertView: the grip-site position and orientation, the gripper opening, the
poses of the manipulated object and the target (as chosen in libero_adapter.py), and their
world-frame bounding boxes (from the collision geoms: the expert needs an object's size to know
where to grasp and how high to carry it). It returns LIBERO's 7-D OSC delta action from a
proportional controller, clipped to [-1, 1]. Experts are small phase machines; their phase is
part of the adapter's snapshot (state() / set_state()).

  PickPlace  (On/In A B, every libero_object and libero_spatial task, 6 libero_goal tasks):
             above the grasp point, descend, close, lift, carry above the target, lower until the
             object touches (or is just above) the target, open, retreat. Small objects are
             grasped at their centre; objects wider than the gripper (bowls) at the rim.
  PlatePickPlace (push_the_plate_to_the_front_of_the_stove): PickPlace of the plate by its rim
             (LIBERO's goal only asks for the plate over the region); the outer finger's whole
             width must clear the bowl beside it.                                  [10/10]
  TurnOn     (turn_on_the_stove): fingers closed across the knob's ridge from above, the grip
             site on the hinge axis, then twist the gripper about z; the knob turns with it.
                                                                                    [10/10]
  OpenDrawer (open_the_middle_drawer_of_the_cabinet, and the second step of
             open_the_top_drawer_and_put_the_bowl_inside): turn the gripper horizontal facing
             the drawer front above it, come down and in with the fingers half open, close on
             the handle bar (fingers above and below it), pull along the opening direction.
                                                                                    [10/10]
  Sequence   (open_the_top_drawer_and_put_the_bowl_inside): Shove the bowl sideways from under
             the open drawer's footprint, OpenDrawer, then DrawerPlace (PickPlace whose rim grasp
             keeps the whole hand clear of the drawer, lowering the bowl onto the drawer floor).
                                                                                    [10/10]
  CloseDrawer (the (Close R) of a drawer region): fingers closed, the gripper pointing down but
             tipped towards the cabinet (the hand clear of the drawer above), the fingertips
             in front of the handle bar push the drawer shut, then back off.
  Compound   (a goal of several predicates: LIBERO-10, LIBERO-90): one of the above per subgoal
             in the adapter's order (libero_adapter.ordered_goal), each run until it has let go;
             then on to the first subgoal that does not hold (or the same one again).
Measured with expert_success.py on init states 0-9 (bridges/libero/measured/).
"""
import math

import numpy as np

POS_SCALE = 0.05  # metres per unit of action (robosuite OSC_POSE default output_max)
ROT_SCALE = 0.5   # radians per unit of action
OPEN, CLOSE = -1.0, 1.0
GRIPPER_SPAN = 0.075  # an object narrower than this (along the finger axis) is grasped whole


def _quat2mat(q):
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _axis_angle(R):
    """Axis-angle vector of rotation matrix R."""
    c = max(-1.0, min(1.0, (np.trace(R) - 1) / 2))
    ang = math.acos(c)
    if ang < 1e-6:
        return np.zeros(3)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = np.linalg.norm(v)
    if s < 1e-9:  # 180 degrees
        w, V = np.linalg.eigh((R + np.eye(3)) / 2)
        return V[:, -1] * ang
    return v / s * ang


# The gripper pointing straight down, fingers closing along world y (the LIBERO start pose).
R_DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


def _axis_rot(k, a):
    k = np.asarray(k, dtype=np.float64) / np.linalg.norm(k)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def nearer_yaw(yaw, hand_R, tie=0.0):
    """Of yaw and yaw + k pi (the same grip: the fingers are symmetric), the one nearest the
    hand's yaw now, in (-pi, pi]; `tie` weighs |yaw| to break ties."""
    psi = math.atan2(hand_R[1, 0], hand_R[0, 0])
    y = min((yaw + k * math.pi for k in (-2, -1, 0, 1, 2)),
            key=lambda y: abs(math.remainder(y - psi, 2 * math.pi)) + tie * abs(y))
    return math.remainder(y, 2 * math.pi)


def _rz(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class ExpertView:
    """The privileged state an expert may read, taken from a libero_adapter.Subgoal (its task's
    robot and scene, and its own object, target and joint)."""

    def __init__(self, te, step):
        self.te = te
        self.step = step
        self.hand, q = te.eef()
        self.hand_R = _quat2mat(q)
        self.opening = te.gripper_opening()
        self.obj_pos, self.obj_quat = te.object_pose()
        self.target_pos, self.target_quat = te.target_pose()
        self.joint = te.joint_value()

    def obj_box(self):
        if self.te.kind in ("open", "close", "turnon"):
            return None
        return body_aabb(self.te, self.te.obj_name)

    def target_box(self):
        """The target's bounding box; for a region site, its parent's (the basket, stove,
        cabinet, rack), except table and floor regions (None: use the site's height)."""
        name = self.te.target_name
        if name is None:
            return None
        sites = self.te.e.object_sites_dict
        if name in sites:
            name = sites[name].parent_name
            if name is None or name not in self.te.e.obj_body_id:
                return None
        return body_aabb(self.te, name)


def _body_geoms(te, name):
    cache = te.__dict__.setdefault("_geom_cache", {})
    if name in cache:
        return cache[name]
    m = te.sim.model
    root = te.e.obj_body_id[name]
    bodies = {root}
    for b in range(m.nbody):
        p = b
        while p > 0:
            if p == root:
                bodies.add(b)
                break
            p = m.body_parentid[p]
    geoms = [g for g in range(m.ngeom)
             if m.geom_bodyid[g] in bodies and (m.geom_contype[g] or m.geom_conaffinity[g])]
    local = []
    for g in geoms:
        t = m.geom_type[g]
        size = m.geom_size[g]
        if t == 7:  # mesh
            mid = m.geom_dataid[g]
            a, n = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
            local.append(np.array(m.mesh_vert[a:a + n], dtype=np.float64))
        elif t == 6:  # box
            sx, sy, sz = size
            local.append(np.array([[i * sx, j * sy, k * sz] for i in (-1, 1) for j in (-1, 1)
                                   for k in (-1, 1)]))
        elif t == 5:  # cylinder (radius, half-height)
            r, hh = size[0], size[1]
            local.append(np.array([[r * math.cos(a), r * math.sin(a), k * hh]
                                   for a in np.linspace(0, 2 * math.pi, 12, endpoint=False)
                                   for k in (-1, 1)]))
        else:
            r = m.geom_rbound[g]
            local.append(np.array([[i * r, j * r, k * r] for i in (-1, 1) for j in (-1, 1)
                                   for k in (-1, 1)]))
    cache[name] = list(zip(geoms, local))
    return cache[name]


def object_points(te, name):
    """World-frame points bounding a body's collision geoms (mesh vertices, box corners)."""
    d = te.sim.data
    pts = []
    for g, v in _body_geoms(te, name):
        pts.append(d.geom_xpos[g] + v @ d.geom_xmat[g].reshape(3, 3).T)
    if not pts:
        p = np.array(d.body_xpos[te.e.obj_body_id[name]])
        return np.stack([p - 0.01, p + 0.01])
    return np.concatenate(pts)


def narrowest_side(xy):
    """(width, angle, centre along it) of the narrowest horizontal extent of points xy."""
    best = None
    for th in np.linspace(0.0, math.pi, 36, endpoint=False):
        d = np.array([math.cos(th), math.sin(th)])
        pr = xy @ d
        w = pr.max() - pr.min()
        if best is None or w < best[0]:
            best = (w, th, 0.5 * (pr.max() + pr.min()))
    return best


def obstacle_boxes(te, exclude):
    """Oriented boxes (centre, rotation, half sizes) of the collision geoms of every object and
    fixture except `exclude` (a mesh geom's box is its vertices' box in the geom frame)."""
    m, d = te.sim.model, te.sim.data
    out = []
    names = [n for n in list(te.e.objects_dict) + list(te.e.fixtures_dict) if n != exclude]
    for n in names:
        for g, v in _body_geoms(te, n):
            lo, hi = v.min(axis=0), v.max(axis=0)
            R = d.geom_xmat[g].reshape(3, 3)
            out.append((d.geom_xpos[g] + R @ ((lo + hi) / 2), R, (hi - lo) / 2))
    return out


def _dist_to_boxes(p, boxes):
    best = 1.0
    for c, R, h in boxes:
        q = np.abs(R.T @ (p - c)) - h
        best = min(best, float(np.linalg.norm(np.maximum(q, 0.0))))
    return best


def body_aabb(te, name):
    pts = object_points(te, name)
    return pts.min(axis=0), pts.max(axis=0)


class Expert:
    """Phase machine base: phase, a step counter in the phase, and a few remembered values."""

    NMEM = 6

    def __init__(self, te):
        self.te = te
        self.phase = 0
        self.count = 0
        self.retries = 0
        self.mem = [0.0] * self.NMEM
        self.yaw = 0.0

    def state(self):
        return [float(self.phase), float(self.count), float(self.retries), float(self.yaw)] + list(self.mem)

    def set_state(self, s):
        if not s:
            return
        self.phase, self.count, self.retries = int(s[0]), int(s[1]), int(s[2])
        self.yaw = float(s[3])
        self.mem = [float(x) for x in s[4:4 + self.NMEM]]

    def goto(self, v, target, gripper, gain=10.0, R_target=None):
        a = np.zeros(7)
        a[:3] = np.clip(gain * (np.asarray(target) - v.hand) * POS_SCALE / POS_SCALE, -1, 1)
        if R_target is None:
            R_target = self.down_rotation(target)
        aa = _axis_angle(R_target @ v.hand_R.T)
        a[3:6] = np.clip(aa / ROT_SCALE * 1.5, -1, 1)
        a[6] = gripper
        return a

    def down_rotation(self, target):
        """Gripper pointing down, turned by self.yaw; far from the robot it also tips forward
        (away from the base) by up to TILT rad, without which the arm cannot reach the floor
        at the far side of the LIBERO-Object scene."""
        base = self.te.e.robots[0].base_pos
        rho = np.asarray(target[:2], dtype=np.float64) - np.asarray(base[:2])
        r = float(np.linalg.norm(rho))
        R = _rz(self.yaw) @ R_DOWN
        a = self.TILT * min(1.0, max(0.0, (r - self.TILT_FROM) / 0.1))
        if a <= 0 or r < 1e-6:
            return R
        rho /= r
        k = np.array([rho[1], -rho[0], 0.0])
        return _axis_rot(k, a) @ R

    TILT, TILT_FROM = 0.35, 0.55

    def next(self, phase):
        self.phase = phase
        self.count = 0

    def finished(self, v):
        """Whether the primitive has done its part and let go (a compound expert's cue to start
        the next subgoal's primitive)."""
        return False

    def act(self, v):
        a = self._act(v)
        self.count += 1
        return np.clip(a, -1.0, 1.0)


class PickPlace(Expert):
    """mem: grasp point minus object position (3), object bottom when grasped, hand height at
    the last stall check, hand-above-object-bottom when lifted."""

    RIM_INSET = 0.012  # a rim grasp's centre inside the object's outer edge
    RIM_DEPTH = 0.012  # and below its top
    CARRY_CLEAR = 0.06  # carried object's bottom above the target's top
    LIFT = 0.12  # and at least this far above where it stood

    def grasp_point(self, v):
        """Where the grip site goes, and (in self.yaw) how the gripper turns about z."""
        pts = object_points(self.te, self.te.obj_name)
        width, th, mid = narrowest_side(pts[:, :2])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        xy = pts[:, :2]
        if width <= GRIPPER_SPAN:
            # grasp it whole, the fingers closing across its narrowest horizontal side
            d = np.array([math.cos(th), math.sin(th)])
            n = np.array([-d[1], d[0]])
            pn = xy @ n
            c = d * mid + n * 0.5 * (pn.max() + pn.min())
            yaw = th + math.pi / 2
            while yaw > math.pi / 2:
                yaw -= math.pi
            while yaw < -math.pi / 2:
                yaw += math.pi
            self.yaw = yaw
            z = max(hi[2] - min(0.03, 0.5 * (hi[2] - lo[2])), lo[2] + 0.012)
            return np.array([c[0], c[1], z])
        # Wider than the gripper every way (a bowl): take the rim, fingers straddling the wall,
        # on whichever of the four sides leaves the most room for the outer finger and the hand.
        c = (lo + hi) / 2
        z = hi[2] - self.RIM_DEPTH
        obbs = obstacle_boxes(self.te, exclude=self.te.obj_name)
        best = None
        for out, yaw in (((0, 1), 0.0), ((0, -1), 0.0), ((1, 0), math.pi / 2), ((-1, 0), math.pi / 2)):
            out = np.array([out[0], out[1], 0.0])
            edge = hi if out.sum() > 0 else lo
            gp = c.copy()
            k = 0 if out[0] else 1
            gp[k] = edge[k] - self.RIM_INSET * out[k]
            gp[2] = z
            room = min(_dist_to_boxes(p, obbs) for p in self.rim_probes(gp, out))
            # enough room (1.2 cm past the open outer finger) first, then the side nearest the
            # robot (far reaches fail)
            reach = float(np.linalg.norm(gp[:2] - np.asarray(self.te.e.robots[0].base_pos[:2])))
            score = (min(room, 0.012), -reach)
            if best is None or score > best[0]:
                best = (score, gp, yaw)
        self.yaw = best[2]
        return best[1]

    def travel_height(self, v):
        """The least height of the hand on its way to above the grasp point."""
        return v.hand[2]

    def finished(self, v):
        """Let go and risen a little (the object has had time to settle)."""
        return self.phase == 7 and self.count >= 8

    def rim_probes(self, gp, out):
        """Points that must stay clear of other objects for a rim grasp at gp with the outer
        finger on side `out`: the outer finger, above it, and the hand over both sides."""
        return [gp + out * 0.045, gp + out * 0.045 + [0, 0, 0.03], gp + out * 0.08 + [0, 0, 0.08],
                gp - out * 0.08 + [0, 0, 0.08], gp + [0, 0, 0.08]]

    def target_top(self, v):
        """The height the carried object must clear."""
        tb = v.target_box()
        if tb is not None:
            return float(tb[1][2])
        return float(v.target_pos[2])

    def release_top(self, v):
        """The surface the object is lowered onto before letting go."""
        return self.target_top(v)

    def _act(self, v):
        ph = self.phase
        if ph == 0:  # above the grasp point (chosen once, on entering the phase)
            if self.count == 0:
                self.mem[0:3] = list(self.grasp_point(v) - v.obj_pos)
                # the fingers are symmetric: of yaw and yaw + pi take the one nearer the hand's
                self.yaw = nearer_yaw(self.yaw, v.hand_R, tie=1e-9)
            gp = v.obj_pos + np.array(self.mem[0:3])
            goal = gp + np.array([0, 0, 0.08])
            if np.linalg.norm((goal - v.hand)[:2]) > 0.03:  # no going down while still far
                goal[2] = max(goal[2], self.travel_height(v))
            if np.linalg.norm((goal - v.hand)[:2]) < 0.01 and abs(goal[2] - v.hand[2]) < 0.02 or self.count > 80:
                self.next(1)
            return self.goto(v, goal, OPEN)
        gp = v.obj_pos + np.array(self.mem[0:3])
        if ph == 1:  # descend
            if np.linalg.norm(gp - v.hand) < 0.008 or self.count > 40:
                self.next(2)
            return self.goto(v, gp, OPEN)
        if ph == 2:  # close
            if self.count >= 12:
                self.mem[3] = float(v.obj_box()[0][2])
                self.next(3)
            return self.goto(v, gp, CLOSE)
        lo, hi = v.obj_box()
        top = self.target_top(v)
        carry_z = max(top + self.CARRY_CLEAR + (v.hand[2] - lo[2]), self.mem[3] + self.LIFT + (v.hand[2] - lo[2]))
        if ph == 3:  # lift
            goal = np.array([v.hand[0], v.hand[1], carry_z])
            if v.hand[2] > carry_z - 0.02 or self.count > 50:
                if lo[2] < self.mem[3] + 0.03:  # it did not come up: not holding it, again
                    self.retries += 1
                    self.next(8)
                else:
                    self.mem[5] = float(v.hand[2] - lo[2])
                    self.next(4)
            return self.goto(v, goal, CLOSE)
        off = v.hand[:2] - v.obj_pos[:2]
        above = np.array([v.target_pos[0] + off[0], v.target_pos[1] + off[1], carry_z])
        if ph == 4:  # carry above the target
            if v.hand[2] - lo[2] > self.mem[5] + 0.04:  # dropped it
                self.retries += 1
                self.next(8)
                return self.goto(v, v.hand + np.array([0, 0, 0.05]), OPEN)
            if np.linalg.norm((above - v.hand)[:2]) < 0.008 or self.count > 120:
                self.next(5)
            return self.goto(v, above, CLOSE)
        if ph == 5:  # lower until the object is just above the target or stops going down
            goal = above.copy()
            goal[2] = v.hand[2] - 0.04
            self.mem[4] = self.mem[4] if self.count else v.hand[2]
            stalled = self.count > 6 and v.hand[2] > self.mem[4] - 0.002
            if self.count % 6 == 0:
                self.mem[4] = v.hand[2]
            if lo[2] < self.release_top(v) + 0.015 or stalled or self.count > 60:
                self.next(6)
            return self.goto(v, goal, CLOSE, gain=5.0)
        if ph == 6:  # open
            if self.count >= 10:
                self.next(7)
            return self.goto(v, v.hand, OPEN)
        if ph == 7:  # retreat
            return self.goto(v, np.array([v.hand[0], v.hand[1], carry_z + 0.05]), OPEN)
        if ph == 8:  # retry: open and rise, then start over
            if self.count >= 10:
                self.next(0)
            return self.goto(v, v.hand + np.array([0, 0, 0.03]), OPEN)
        return np.zeros(7)


class PlatePickPlace(PickPlace):
    """PickPlace for a plate (push_the_plate_to_the_front_of_the_stove: LIBERO's goal only asks
    for the plate's centre over the region, so it is carried there rather than pushed, which
    would shove the cream cheese standing in the way). The rim is low, so the open outer finger
    comes down almost to the table beside it: its whole width, not only its centre, must clear a
    neighbouring bowl's rim."""

    def rim_probes(self, gp, out):
        return super().rim_probes(gp, out) + [gp + out * 0.065, gp + out * 0.065 + [0, 0, 0.03]]


def knob_ridge(te):
    """The stove knob's grip ridge: the top of its highest collision geom and the horizontal
    angle of that geom's long side (the knob is a flat disc with one bar standing on it)."""
    m, d = te.sim.model, te.sim.data
    best = None
    for g in range(m.ngeom):
        if m.geom_bodyid[g] != te.knob_body or not (m.geom_contype[g] or m.geom_conaffinity[g]):
            continue
        R = d.geom_xmat[g].reshape(3, 3)
        h = np.asarray(m.geom_size[g][:3])
        top = float(d.geom_xpos[g][2] + np.abs(R[2]) @ h)
        if best is None or top > best[0]:
            # the box axis with the longest horizontal extent
            ext = [h[i] * np.linalg.norm(R[:2, i]) for i in range(3)]
            i = int(np.argmax(ext))
            best = (top, math.atan2(R[1, i], R[0, i]))
    return best


class TurnOn(Expert):
    """Grasp the knob's ridge from above (fingers closing across it, the grip site on the hinge
    axis) and twist the gripper counter-clockwise about z, which turns the knob with it.

    mem: grasp point (3), the gripper yaw at the grasp, the knob angle at the last stall check."""

    DEPTH = 0.02     # grip site below the ridge top (the finger pads clear the disc under it)
    ON = 0.8         # knob angle to turn to (LIBERO counts the stove on from 0.5)
    ENOUGH = 0.6     # a knob that stops turning past this angle is left on
    LEAD = 0.35      # how far the commanded gripper yaw runs ahead of the knob, rad

    def twist_rotation(self, yaw):
        return _rz(yaw) @ R_DOWN

    def finished(self, v):
        return self.phase == 4 and self.count >= 14

    def _act(self, v):
        ph = self.phase
        q = v.joint
        if ph == 0:  # above the ridge, open, turned so the fingers close across it
            if self.count == 0:
                top, ridge = knob_ridge(self.te)
                gp = np.array([v.obj_pos[0], v.obj_pos[1], top - self.DEPTH])
                self.mem[0:3] = list(gp)
                # fingers close along the hand's y axis (world y at yaw 0): across the ridge
                # when the yaw equals the ridge angle; of the two symmetric yaws, the nearer
                self.yaw = nearer_yaw(ridge, v.hand_R)
                self.mem[3] = self.yaw - q  # the gripper yaw that matches knob angle 0
            gp = np.array(self.mem[0:3])
            goal = gp + np.array([0, 0, 0.08])
            R = self.twist_rotation(self.yaw)
            if (np.linalg.norm(goal - v.hand) < 0.01 and _rot_err(R, v.hand_R) < 0.05) or self.count > 80:
                self.next(1)
            return self.goto(v, goal, OPEN, R_target=R)
        gp = np.array(self.mem[0:3])
        if ph == 1:  # straight down onto the ridge
            if np.linalg.norm(gp - v.hand) < 0.006 or self.count > 40:
                self.next(2)
            return self.goto(v, gp, OPEN, R_target=self.twist_rotation(self.yaw))
        if ph == 2:  # close on it
            if self.count >= 12:
                self.mem[4] = q
                self.next(3)
            return self.goto(v, gp, CLOSE, R_target=self.twist_rotation(self.yaw))
        if ph == 3:  # twist, the commanded yaw leading the knob angle by LEAD
            if q > self.ON:
                self.next(4)
            elif self.count % 20 == 19:
                if q < self.mem[4] + 0.02 or self.count > 120:
                    if q > self.ENOUGH:  # stuck short of ON but on: done
                        self.next(4)
                    else:  # slipped off or stuck: again
                        self.retries += 1
                        self.next(5)
                self.mem[4] = q
            yaw = self.mem[3] + min(q + self.LEAD, self.ON + 0.1)
            return self.goto(v, gp, CLOSE, R_target=self.twist_rotation(yaw))
        if ph == 4:  # let go and rise, the gripper keeping its yaw
            yaw = self.mem[3] + q
            up = gp + np.array([0, 0, 0.06 if self.count > 8 else 0.0])
            return self.goto(v, up, OPEN, R_target=self.twist_rotation(yaw))
        if ph == 5:  # retry: open and rise, then start over from the knob as it is now
            if self.count >= 12:
                self.next(0)
            yaw = math.atan2(v.hand_R[1, 0], v.hand_R[0, 0])
            return self.goto(v, gp + np.array([0, 0, 0.05]), OPEN, R_target=self.twist_rotation(yaw))
        return np.zeros(7)


def _front_grasp_rotation(u):
    """The gripper pointing horizontally along -u (at a drawer front), fingers closing along z."""
    z = -np.asarray(u, dtype=np.float64)
    z[2] = 0.0
    z /= np.linalg.norm(z)
    y = np.array([0.0, 0.0, 1.0])
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=1)


def _rot_err(R_target, R):
    return float(np.linalg.norm(_axis_angle(R_target @ R.T)))


def hold_opening(v, want, tol=0.08):
    """Gripper action that drives the opening towards `want` and then holds it (the Panda
    gripper integrates the sign of its action; 0 keeps the fingers where they are)."""
    if v.opening < want - tol:
        return OPEN
    if v.opening > want + tol:
        return CLOSE
    return 0.0


class OpenDrawer(Expert):
    """Turn the gripper horizontal facing the drawer front, close the fingers around the handle
    bar (one above, one below), pull along the opening direction, let go, back off and up, and
    turn the gripper back down.

    The fingers stay half open on the way in: fully open, the lower one hangs below the bar far
    enough to catch the rim of a plate standing in front of the cabinet. The hand reaches the
    front from above, so that it does not sweep through objects on the table while it turns."""

    OPENED = -0.152  # slide qpos to pull to (LIBERO counts the drawer open below -0.14)
    STANDOFF = 0.08  # the pre-grasp point, in front of the bar along the opening direction
    CLEAR = 0.05     # approach height above the pre-grasp point
    LEAD = 0.08      # how far ahead of the bar the hand is driven while pulling
    HALF = 0.5       # gripper opening on the way in (the fingers ~2 cm above and below the bar)
    RAISE = 0.006    # grip site above the bar centre: the lower finger has the least room

    def _act(self, v):
        dr = v.te.drawer
        h = dr.handle_pos() + np.array([0.0, 0.0, self.RAISE])
        q = dr.qpos()
        u = dr.open_dir
        Rf = _front_grasp_rotation(u)
        ph = self.phase
        if ph == 0:  # above the pre-grasp point, turning the gripper (never lower than now)
            goal = h + u * self.STANDOFF + np.array([0.0, 0.0, self.CLEAR])
            if np.linalg.norm((goal - v.hand)[:2]) > 0.03:
                goal[2] = max(goal[2], v.hand[2])
            if (np.linalg.norm(goal - v.hand) < 0.015 and _rot_err(Rf, v.hand_R) < 0.08) or self.count > 80:
                self.next(1)
            return self.goto(v, goal, hold_opening(v, self.HALF), R_target=Rf)
        if ph == 1:  # down and in onto the bar, on a line that keeps the lower finger below it
            goal = h + u * 0.004
            if np.linalg.norm(goal - v.hand) < 0.008 or self.count > 40:
                self.next(2)
            return self.goto(v, goal, hold_opening(v, self.HALF), R_target=Rf)
        if ph == 2:  # close
            if self.count >= 8:
                self.next(3)
            return self.goto(v, h + u * 0.004, CLOSE, R_target=Rf)
        if ph == 3:  # pull
            if q < self.OPENED or self.count > 80:
                self.next(4)
            return self.goto(v, h + u * self.LEAD, CLOSE, R_target=Rf)
        if ph == 4:  # let go
            if self.count >= 6:
                self.next(5)
            return self.goto(v, v.hand, OPEN, R_target=Rf)
        goal = h + u * 0.08 + np.array([0.0, 0.0, 0.09])
        if ph == 5:  # back off and up, over the drawer's front
            d = v.hand - h
            if (float(d @ u) > 0.03 and d[2] > 0.04) or self.count > 40:
                self.next(6)
            return self.goto(v, goal, OPEN, R_target=Rf)
        # on up, turning the gripper back down
        return self.goto(v, goal, OPEN)

    def finished(self, v):
        return self.let_go(v)

    def let_go(self, v):
        """Whether the hand has released the open drawer, is out in front of and above its
        handle (clear of the drawer for whatever comes next) and points down again."""
        d = v.hand - v.te.drawer.handle_pos()
        pointing_down = v.hand_R[2, 2] < -0.8
        return self.phase >= 6 and pointing_down and float(d @ v.te.drawer.open_dir) > 0.04 and d[2] > 0.06


def body_box_points(te, body):
    """World-frame corners of the box collision geoms of one MuJoCo body."""
    m, d = te.sim.model, te.sim.data
    pts = []
    for g in range(m.ngeom):
        if m.geom_bodyid[g] != body or not m.geom_contype[g] or m.geom_type[g] != 6:
            continue
        R = d.geom_xmat[g].reshape(3, 3)
        h = m.geom_size[g]
        corners = np.array([[i * h[0], j * h[1], k * h[2]]
                            for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)])
        pts.append(d.geom_xpos[g] + corners @ R.T)
    return np.concatenate(pts)


HAND_HALF_DEPTH = 0.032  # the Panda hand's half size across its finger axis


class Shove(Expert):
    """Push the object (closed fingers against its side, below its top) a given distance along a
    horizontal direction, then rise. mem: direction (2), distance, start projection."""

    def setup(self, direction, distance):
        self.mem[0:2] = [float(direction[0]), float(direction[1])]
        self.mem[2] = float(distance)

    def done(self, v):
        """Pushed and risen off the object's top."""
        return self.phase >= 3 and v.hand[2] > v.obj_box()[1][2] + 0.03

    def _act(self, v):
        l = np.array([self.mem[0], self.mem[1], 0.0])
        lo, hi = v.obj_box()
        c = (lo + hi) / 2
        r = float(np.max(np.abs((np.array([lo, hi]) - c)[:, :2] @ l[:2])))  # half size along l
        z = hi[2] - 0.012
        start = np.array([c[0], c[1], z]) - l * (r + 0.02)
        ph = self.phase
        if ph == 0:  # above the start point, fingers closed across the push direction
            if self.count == 0:
                # fingers along the hand's y axis, so yaw = the angle of l puts them across it;
                # of that yaw and yaw + pi (the same paddle), the one nearer the hand's
                self.yaw = nearer_yaw(math.atan2(l[1], l[0]), v.hand_R)
                self.mem[3] = float(c[:2] @ l[:2])
            goal = start + np.array([0.0, 0.0, 0.03])
            if np.linalg.norm(goal - v.hand) < 0.02 or self.count > 60:
                self.next(1)
            return self.goto(v, goal, CLOSE)
        if ph == 1:  # down beside the object
            if np.linalg.norm(start - v.hand) < 0.015 or self.count > 30:
                self.next(2)
            return self.goto(v, start, CLOSE)
        if ph == 2:  # push along l, staying on the line through the object's centre
            moved = float(c[:2] @ l[:2]) - self.mem[3]
            if moved >= self.mem[2] - 0.008 or self.count > 40:  # (it slides on a little)
                self.next(3)
            behind = np.array([c[0], c[1], z]) - l * (r + 0.005)
            goal = behind + l * 0.04  # (the hand is compliant: it lags what it is told)
            return self.goto(v, goal, CLOSE)
        return self.goto(v, np.array([v.hand[0], v.hand[1], z + 0.08]), CLOSE)


class DrawerPlace(PickPlace):
    """PickPlace into an open drawer: the hand (20 cm along its finger axis) must be clear of the
    drawer where it grasps, the object is carried over the cabinet and lowered onto the drawer
    floor (the region's bottom) instead of released at the cabinet's top."""

    def rim_probes(self, gp, out):
        perp = np.array([-out[1], out[0], 0.0])
        # the hand's box: 3 to 12 cm above the grip site, 10 cm either way along the finger axis
        hand = [gp + out * k + perp * w + [0, 0, h] for k in (-0.1, 0.0, 0.1)
                for w in (-HAND_HALF_DEPTH, HAND_HALF_DEPTH) for h in (0.035, 0.08, 0.125)]
        return super().rim_probes(gp, out) + hand

    # the bowl's wall is thin and flares outward: pinch its middle (4.5 mm inside the edge at
    # this depth), deeper, so that the outer finger does not shove the bowl before the inner
    # one arrives and the pads hold more of the wall
    RIM_INSET = 0.006
    RIM_DEPTH = 0.016
    CARRY_CLEAR = 0.015  # over the drawer's walls only (its floor is far below them)

    def travel_height(self, v):
        # the hand comes from the drawer's handle: keep its underside over the drawer's walls
        top = float(body_box_points(self.te, self.te.drawer.body)[:, 2].max())
        return max(v.hand[2], top + 0.06)

    def release_top(self, v):
        site = self.te.target_name
        so = self.te.e.object_sites_dict[site]
        size = np.abs(self.te.sim.data.get_site_xmat(site) @ np.asarray(so.size))
        return float(v.target_pos[2] - size[2])


class Sequence(Expert):
    """open_the_top_drawer_and_put_the_bowl_inside: the open top drawer overhangs the bowl, so
    that no grasp of its rim leaves the hand clear of it. First shove the bowl sideways (along
    the drawer front, away from the cabinet) until a grasp across the drawer's opening
    direction is clear of the drawer, then open the drawer, then pick and place the bowl in it.
    Phases: 0 shove, 1 open, 2 pick and place."""

    MARGIN = 0.016  # hand to drawer side wall after the shove

    def __init__(self, te):
        super().__init__(te)
        self.s = Shove(te)
        self.a = OpenDrawer(te)
        self.b = DrawerPlace(te)

    def parts(self):
        return (self.s, self.a, self.b)

    def state(self):
        out = [float(self.phase)]
        for p in self.parts():
            out += p.state()
        return out

    def set_state(self, s):
        if not s:
            return
        self.phase = int(s[0])
        i = 1
        for p in self.parts():
            n = len(p.state())
            p.set_state(s[i:i + n])
            i += n

    def finished(self, v):
        return self.phase == 2 and self.b.finished(v)

    @property
    def retries(self):
        return sum(p.retries for p in self.parts())

    @retries.setter
    def retries(self, value):
        pass

    def shove_plan(self, v):
        """Direction (away from the drawer, across its opening direction) and distance."""
        dr = v.te.drawer
        u = dr.open_dir
        l = np.array([-u[1], u[0], 0.0])
        pts = body_box_points(v.te, dr.body)
        lo, hi = v.obj_box()
        c = (lo + hi) / 2
        mid = pts.mean(axis=0)
        if (c - mid)[:2] @ l[:2] < 0:
            l = -l
        edge = float(np.max(pts[:, :2] @ l[:2]))
        need = edge + HAND_HALF_DEPTH + self.MARGIN - float(c[:2] @ l[:2])
        return l, max(0.0, need)

    def act(self, v):
        if self.phase == 0:
            if self.s.phase == 0 and self.s.count == 0:
                l, dist = self.shove_plan(v)
                if dist <= 0.0:
                    self.phase = 1
                else:
                    self.s.setup(l, dist)
            if self.phase == 0:
                if not self.s.done(v):
                    return self.s.act(v)
                self.phase = 1
        if self.phase == 1:
            if v.te.drawer.qpos() < -0.14 and self.a.let_go(v):
                self.phase = 2
            else:
                return self.a.act(v)
        return self.b.act(v)


class CloseDrawer(Expert):
    """Push an open drawer shut: fingers closed, the gripper pointing down but tipped towards
    the cabinet by PUSH_TILT (so that the hand above the fingers stays out in front, clear of
    the drawer above this one), the fingertips come down in front of the handle bar and drive
    through it along the closing direction (the slide is damped: the target stays a few
    centimetres ahead of the hand), then back off and up. LIBERO counts the drawer shut above
    slide 0; its range ends at +0.01."""

    SHUT = 0.003      # slide qpos to push to
    STANDOFF = 0.035  # grip site in front of the handle bar's centre when the push starts
    CLEAR = 0.08      # approach height above that point
    LEAD = 0.06       # how far behind the bar the hand is driven while pushing
    PUSH_TILT = 0.9   # rad

    def push_rotation(self, u):
        k = np.cross([0.0, 0.0, 1.0], u)
        return _axis_rot(k, self.PUSH_TILT) @ _rz(self.yaw) @ R_DOWN

    def _act(self, v):
        dr = self.te.drawer
        h = dr.handle_pos()
        u = dr.open_dir
        q = dr.qpos()
        if self.phase == 0 and self.count == 0:
            # the finger pads facing the push (fingers close along the hand's y axis)
            self.yaw = nearer_yaw(math.atan2(u[1], u[0]) + math.pi / 2, v.hand_R)
        R = self.push_rotation(u)
        start = h + u * self.STANDOFF
        ph = self.phase
        if ph == 0:  # above the start point, turning the gripper (never lower than now while far)
            goal = start + np.array([0.0, 0.0, self.CLEAR])
            if np.linalg.norm((goal - v.hand)[:2]) > 0.03:
                goal[2] = max(goal[2], v.hand[2])
            if (np.linalg.norm(goal - v.hand) < 0.015 and _rot_err(R, v.hand_R) < 0.1) or self.count > 80:
                self.next(1)
            return self.goto(v, goal, CLOSE, R_target=R)
        if ph == 1:  # down in front of the bar
            if np.linalg.norm(start - v.hand) < 0.01 or self.count > 40:
                self.next(2)
            return self.goto(v, start, CLOSE, R_target=R)
        if ph == 2:  # push along -u
            if q > self.SHUT or self.count > 80:
                self.next(3)
            return self.goto(v, h - u * self.LEAD, CLOSE, R_target=R)
        # back off and up
        return self.goto(v, h + u * 0.08 + np.array([0.0, 0.0, 0.08]), CLOSE, R_target=R)

    def finished(self, v):
        return self.phase == 3 and self.count >= 10


def make_primitive(sub):
    """The expert for one goal predicate (a libero_adapter.Subgoal)."""
    kind = sub.kind
    if kind in ("on", "in"):
        if sub.drawer is not None:
            if sub.drawer.qpos() < -0.14:  # already open (LIBERO-10's bottom drawer)
                return DrawerPlace(sub)
            return Sequence(sub)
        if sub.name.endswith("push_the_plate_to_the_front_of_the_stove"):
            return PlatePickPlace(sub)
        return PickPlace(sub)
    if kind == "turnon":
        return TurnOn(sub)
    if kind == "open" and sub.drawer is not None:
        return OpenDrawer(sub)
    if kind == "close" and sub.drawer is not None:
        return CloseDrawer(sub)
    raise ValueError("no expert for goal %s" % (sub.goal,))


class Compound(Expert):
    """A goal of several predicates: one primitive per subgoal, in the adapter's order. The
    primitive of subgoal k runs until it has let go (`finished`); then the expert moves to the
    task's active subgoal (the first that does not hold), or, when subgoal k still does not
    hold, starts k's primitive over. Its state is k followed by the primitive's."""

    def __init__(self, te):
        super().__init__(te)
        for s in te.subgoals:  # refuse a goal with an unsupported predicate now, not midway
            make_primitive(s)
        self.k = te.active
        self.prim = make_primitive(te.subgoals[self.k])
        self.restarts = 0

    @property
    def retries(self):
        return self.restarts + self.prim.retries

    @retries.setter
    def retries(self, value):
        pass

    def state(self):
        return [float(self.k), float(self.restarts)] + self.prim.state()

    def set_state(self, s):
        if not s:
            return
        self.k, self.restarts = int(s[0]), int(s[1])
        self.prim = make_primitive(self.te.subgoals[self.k])
        self.prim.set_state(list(s[2:]))
        self.phase = self.prim.phase

    def act(self, v):
        """v: the view of the task's active subgoal (which k may still be finishing)."""
        te = self.te
        view = v if self.k == te.active else ExpertView(te.subgoals[self.k], v.step)
        if self.prim.finished(view):
            if te.active == self.k:
                self.restarts += 1
            self.k = te.active
            self.prim = make_primitive(te.subgoals[self.k])
            view = v
        a = self.prim.act(view)
        self.phase = self.prim.phase
        return a


def make_expert(te):
    """The expert for a libero_adapter.TaskEnv's whole goal."""
    if len(te.subgoals) > 1:
        return Compound(te)
    return make_primitive(te.subgoals[0])
