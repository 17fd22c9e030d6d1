"""Collision spheres fitted to the URDF, self-collision pairs, and batched signed distances.

    model = robot.collision                      # fitted on first use, then kept
    model.links, model.centers["panda_link3"], model.radii["panda_link3"]
    X = model.sphere_positions(q)                # (*batch, S, 3) in the base frame [m]
    world = difik.World().add_box("table", center=(0.5, 0, -0.02), size=(1, 1, 0.04))
    d = difik.collision.min_distance(robot, q, world=world)            # (*batch,), autograd
    res = difik.collision.distances(robot, q, world=world)             # per pair, closest pair
    difik.collision.pairs(robot)                 # the self-collision pairs checked

**The model.** Every URDF link with ``<collision>`` elements (meshes: binary STL read directly,
``.dae``/``.obj``/others by coal's loader; boxes, cylinders, spheres, capsules) gets spheres in
its own frame, fitted by
:func:`difik.spheres.fit_spheres`: conservative (every triangle of its meshes, boxes and of the
prism circumscribed about each cylinder lies inside their union; URDF spheres are kept exactly),
and tight (at most ``max_spheres`` per link, each sticking out of the solid by about ``delta``,
the smallest tolerance that number allows; 10-25 mm on the Panda at 16 spheres). Mesh paths
resolve like the viewer's (:func:`difik.urdf.resolve_mesh_path`: ``package://`` against
example-robot-data, ``package_dirs``, the URDF's folder). A robot loaded from an MJCF gets
MuJoCo's compiled collision geoms instead, its bodies as links, and its ``<contact>`` filters
(``<exclude>``, contype/conaffinity) in place of an SRDF (:mod:`difik.mjcf_collision`).

**Posing.** A link that is one of ``robot.frames`` is posed by :meth:`difik.Robot.fk`. A link
difik does not pose (a Panda finger on the 7-dof chain, a link above the base, the other arm of a
chain robot) is held where its joints' zero, clamped into their limits, puts it, rigidly attached
to its nearest ancestor among the frames (or to the base); its spheres are stored in that
*anchor* frame. ``moving[link]`` says whether any coordinate moves it; links that none moves (the
base and what is fixed to it) are left out of world checks unless ``include_fixed_links=True``:
the robot stands on its table.

**Self-collision pairs** (:func:`self_pairs`, as MoveIt's setup assistant does): every pair of
links with geometry, minus *adjacent* links (links no coordinate moves relative to each other
form one rigid group, fixed joints and joints that are not coordinates alike; pairs within a
group and between groups joined by one joint are adjacent), minus the pairs the robot's SRDF
disables (``<disable_collisions link1= link2=/>``: found next to the URDF for example-robot-data
robots, or given as ``srdf=`` a path or the text), minus the pairs the sphere model finds never
in contact, or always in contact, over ``samples`` random configurations (uniform in the limits,
seeded).

**Distances** are signed [m], negative when the spheres overlap (penetration): for a pair of
links the smallest ``|c_i - c_j| - r_i - r_j`` over their spheres, for a link and an obstacle the
smallest signed distance of its sphere centres to the obstacle minus the radius
(:meth:`difik.World.signed_distance`: exact for boxes, spheres, capsules, half-spaces, point
clouds). Since the spheres contain the links, a distance is never larger than the meshes' own
while they do not touch, and a configuration with ``min_distance > 0`` is collision free (as far
as the collision meshes go). In penetration the depths differ in kind: the spheres give their
centre's depth plus the radius, coal each triangle's own penetration depth, which can be larger;
every contact is flagged all the same. All of it is batched over configurations, in the robot's
dtype and device, and differentiable in ``q`` (the gradient of a minimum is that of its smallest
term; norms have finite gradients at zero).

Measured on the Panda (16 spheres per link at most, 143 in all; 400 random configurations
against a table, a post and a ball; coal on the meshes as the reference): distances never above
coal's where coal is >= 0, median 17 mm below (the table: the bulge under ``panda_link1``;
8 mm against the post and the ball); every self-collision coal finds is flagged. Large links
(Talos, G1) get looser fits at 16 spheres (deltas near 30 mm): pass ``max_spheres=`` for more.
"""

from __future__ import annotations

from ..world import World
from .distances import Distances, distances, min_distance
from .model import (CYLINDER_SIDES, MAX_SPHERES, PAIR_REACH, PAIR_SAMPLES, PAIR_SEED, TOLERANCE,
                    CollisionModel, _adjacent_groups,
                    Placement, Shape, check_request, collision_shapes, fit_link, mesh_triangles,
                    placements, rigid_groups, shape_triangles)
from .pairs import REACH_ARCS, SelfPairs, find_srdf, pairs, parse_srdf, reach_bounds, self_pairs

__all__ = ["CollisionModel", "Distances", "Placement", "SelfPairs", "Shape", "check_request",
           "collision_shapes", "distances", "find_srdf", "fit_link", "min_distance", "pairs",
           "parse_srdf", "placements", "reach_bounds", "rigid_groups", "self_pairs", "World"]
