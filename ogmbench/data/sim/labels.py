"""Class vocabulary of the simulator: nuScenes-lidarseg categories and the agent kinds.

The indices are those of nuScenes-lidarseg (``category.json`` with ``index``), in the order the
devkit's colour map lists them, so labels written here mean what they mean on real data.
"""
from __future__ import annotations

LIDARSEG_CATEGORIES: list[tuple[str, str]] = [
    ("noise", "Any lidar return that does not correspond to a physical object."),
    ("animal", "All animals."),
    ("human.pedestrian.adult", "Adult subcategory."),
    ("human.pedestrian.child", "Child subcategory."),
    ("human.pedestrian.construction_worker", "Construction worker."),
    ("human.pedestrian.personal_mobility", "Personal mobility device."),
    ("human.pedestrian.police_officer", "Police officer."),
    ("human.pedestrian.stroller", "Strollers."),
    ("human.pedestrian.wheelchair", "Wheelchairs."),
    ("movable_object.barrier", "Temporary road barrier."),
    ("movable_object.debris", "Movable object that is left on the driveable surface."),
    ("movable_object.pushable_pullable", "Objects that a pedestrian may push or pull."),
    ("movable_object.trafficcone", "All types of traffic cone."),
    ("static_object.bicycle_rack", "Area or device intended to park or secure the bicycles."),
    ("vehicle.bicycle", "Bicycle, with or without rider."),
    ("vehicle.bus.bendy", "Bendy bus subcategory."),
    ("vehicle.bus.rigid", "Rigid bus subcategory."),
    ("vehicle.car", "Vehicle designed primarily for personal use."),
    ("vehicle.construction", "Vehicles primarily designed for construction."),
    ("vehicle.emergency.ambulance", "All types of ambulances."),
    ("vehicle.emergency.police", "All types of police vehicles."),
    ("vehicle.motorcycle", "Gasoline or electric powered 2-wheeled vehicle."),
    ("vehicle.trailer", "Any vehicle trailer."),
    ("vehicle.truck", "Vehicles primarily designed to haul cargo."),
    ("flat.driveable_surface", "Surfaces should be regarded with no obstacles."),
    ("flat.other", "All other forms of horizontal ground-level structures."),
    ("flat.sidewalk", "Sidewalk, pedestrian walkways, bike paths, etc."),
    ("flat.terrain", "Natural horizontal surfaces such as ground level horizontal vegetation."),
    ("static.manmade", "Includes man-made structures but not limited to: buildings, walls, poles."),
    ("static.other", "Points in the background that are not distinguishable."),
    ("static.vegetation", "Any vegetation in the frame that is higher than the ground."),
    ("vehicle.ego", "The vehicle on which the sensors are mounted."),
]
INDEX = {name: i for i, (name, _) in enumerate(LIDARSEG_CATEGORIES)}

DRIVEABLE = INDEX["flat.driveable_surface"]
SIDEWALK = INDEX["flat.sidewalk"]
TERRAIN = INDEX["flat.terrain"]
MANMADE = INDEX["static.manmade"]
VEGETATION = INDEX["static.vegetation"]
EGO = INDEX["vehicle.ego"]
GROUND_CLASSES = (DRIVEABLE, INDEX["flat.other"], SIDEWALK, TERRAIN)

# Ground raster codes (World.ground) -> lidarseg class and camera colour (RGB).
GROUND_TERRAIN, GROUND_ROAD, GROUND_SIDEWALK, GROUND_WHITE, GROUND_YELLOW, GROUND_PARKING = range(6)
GROUND_LIDARSEG = [TERRAIN, DRIVEABLE, SIDEWALK, DRIVEABLE, DRIVEABLE, DRIVEABLE]
GROUND_RGB = [(96, 120, 64), (70, 70, 74), (150, 148, 140), (225, 225, 220), (215, 180, 40),
              (82, 82, 86)]
GROUND_REFLECTIVITY = [0.25, 0.12, 0.2, 0.6, 0.55, 0.12]

# Agent kinds: lidarseg category, Waymo Label.Type, nuScenes attribute when moving / not moving.
KINDS = {
    "car": ("vehicle.car", 1, "vehicle.moving", "vehicle.stopped"),
    "van": ("vehicle.car", 1, "vehicle.moving", "vehicle.stopped"),
    "truck": ("vehicle.truck", 1, "vehicle.moving", "vehicle.stopped"),
    "bus": ("vehicle.bus.rigid", 1, "vehicle.moving", "vehicle.stopped"),
    "cyclist": ("vehicle.bicycle", 4, "cycle.with_rider", "cycle.with_rider"),
    "pedestrian": ("human.pedestrian.adult", 2, "pedestrian.moving", "pedestrian.standing"),
    "parked": ("vehicle.car", 1, "vehicle.parked", "vehicle.parked"),
}

ATTRIBUTES = [
    ("vehicle.moving", "Vehicle is moving."),
    ("vehicle.stopped", "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move."),
    ("vehicle.parked", "Vehicle is stationary (usually for longer duration) with no immediate intent to move."),
    ("cycle.with_rider", "There is a rider on the bicycle or motorcycle."),
    ("cycle.without_rider", "There is NO rider on the bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
]
