"""Every knob of the synthetic world (`SimParams`) and the presets of the aliasing worlds."""
from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_serializer, model_validator

WorldKind = Literal["town", "suburb", "industrial", "repeated", "corridor", "car_park"]
# Defaults of the aliasing worlds (aliasing.py), used for the fields a SimParams(world=...) does not set.
WORLD_PRESETS: dict[str, dict[str, Any]] = {
    # 4 x 4 blocks of one size (one block drawn from [block_min_m, block_max_m])
    "repeated": {"block_min_m": 58.0, "block_max_m": 58.0},
    # 2 x 2 blocks, each 150-170 m long and CORRIDOR_DEPTH_M deep, walled in at one height; flat, bare; the
    # shorter walk (3 explore edges, 1-edge revisits) keeps an opposite-direction revisit inside 1200 scans
    "corridor": {"blocks_x": 2, "blocks_y": 2, "block_min_m": 150.0, "block_max_m": 170.0, "explore_edges": 3,
                 "revisit_edges": 1, "terrain_amplitude_m": 0.0, "margin_trees": 0, "building_min_height_m": 10.0,
                 "building_max_height_m": 10.0, "pole_spacing_m": 120.0, "sign_probability": 0.0,
                 "street_tree_probability": 0.0, "parking_side_probability": 0.0},
    # other world families (families.py): a vegetated suburb of narrow streets and low houses, hillier
    "suburb": {"road_width_m": 9.0, "sidewalk_width_m": 1.8, "block_min_m": 60.0, "block_max_m": 110.0,
               "lot_min_m": 14.0, "lot_max_m": 24.0, "terrain_amplitude_m": 1.5, "terrain_wavelength_m": 90.0,
               "margin_trees": 300, "street_tree_probability": 0.85, "pole_spacing_m": 40.0,
               "sign_probability": 0.3, "parking_side_probability": 0.4, "car_occupancy": 0.45},
    # an industrial estate: wide roads driven faster, big lots of warehouses, yards and tall fences, few
    # trees; the shorter walk (3 explore edges, 1-edge revisits) keeps revisits inside 1200 scans
    "industrial": {"blocks_x": 3, "blocks_y": 3, "road_width_m": 20.0, "sidewalk_width_m": 2.5,
                   "block_min_m": 90.0, "block_max_m": 130.0, "lot_min_m": 30.0, "lot_max_m": 70.0,
                   "speed_mps": 12.0, "explore_edges": 3, "revisit_edges": 1,
                   "terrain_amplitude_m": 0.3, "margin_trees": 60, "street_tree_probability": 0.15,
                   "pole_spacing_m": 45.0, "sign_probability": 0.6, "parking_side_probability": 0.35,
                   "corner_radius_m": 14.0},
    # 3 x 5 blocks of parking rows between 7 m aisles; poles every ~pole_spacing_m; slower, tighter turns
    "car_park": {"blocks_x": 3, "blocks_y": 5, "block_min_m": 52.0, "block_max_m": 52.0, "road_width_m": 7.0,
                 "terrain_amplitude_m": 0.0, "margin_trees": 0, "pole_spacing_m": 26.0, "speed_mps": 6.0,
                 "corner_radius_m": 7.0},
}


class SimParams(BaseModel):
    """Every knob of the synthetic world; lengths in metres, angles in degrees, times in seconds."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    # world: the town, or an aliasing world (see WORLD_PRESETS; a model_copy(update=...) applies no preset)
    world: WorldKind = "town"
    repeat_jitter: float = Field(0.0, ge=0.0, le=1.0)  # repeated: fraction of lots that differ per block
    # town
    blocks_x: int = Field(4, ge=1)
    blocks_y: int = Field(4, ge=1)
    block_min_m: float = Field(48.0, gt=20.0)
    block_max_m: float = Field(80.0, gt=20.0)
    road_width_m: float = Field(14.0, gt=4.0)
    sidewalk_width_m: float = Field(3.0, gt=0.5)
    curb_height_m: float = Field(0.12, ge=0.0)
    margin_m: float = Field(60.0, ge=0.0)
    ground_cell_m: float = Field(1.5, gt=0.1)
    terrain_amplitude_m: float = Field(0.6, ge=0.0)
    terrain_wavelength_m: float = Field(120.0, gt=1.0)
    lot_min_m: float = Field(10.0, gt=6.0)
    lot_max_m: float = Field(28.0, gt=6.0)
    building_probability: float = Field(0.75, ge=0.0, le=1.0)
    building_min_height_m: float = Field(5.0, gt=1.0)
    building_max_height_m: float = Field(28.0, gt=1.0)
    pole_spacing_m: float = Field(30.0, gt=2.0)
    sign_probability: float = Field(0.5, ge=0.0, le=1.0)
    street_tree_probability: float = Field(0.5, ge=0.0, le=1.0)
    margin_trees: int = Field(150, ge=0)
    # parked cars: a slot is occupied per visit epoch; persistent cars stay for the whole drive
    parking_side_probability: float = Field(0.7, ge=0.0, le=1.0)
    car_occupancy: float = Field(0.6, ge=0.0, le=1.0)
    car_persistent_fraction: float = Field(0.5, ge=0.0, le=1.0)
    # moving cars (SemanticKITTI moving-car): half oncoming, half ahead in the ego's lane
    traffic_cars: int = Field(0, ge=0)
    # route
    num_scans: int = Field(1200, ge=1)
    speed_mps: float = Field(9.5, gt=0.0)
    speed_variation: float = Field(0.1, ge=0.0, lt=0.5)
    max_lateral_accel_mps2: float = Field(3.0, gt=0.0)
    max_accel_mps2: float = Field(1.5, gt=0.0)
    corner_radius_m: float = Field(9.0, gt=2.0)
    lane_offset_m: float = Field(1.3, ge=0.0)
    other_lane_shift_m: float = Field(2.5, ge=0.0)
    explore_edges: int = Field(5, ge=2)
    revisit_edges: int = Field(2, ge=1)
    # sensor (HDL-64E-like)
    num_beams: int = Field(64, ge=1)
    fov_up_deg: float = 2.0
    fov_split_deg: float = -8.5
    fov_down_deg: float = -24.8
    azimuth_steps: int = Field(2000, ge=8)
    max_range_m: float = Field(100.0, gt=0.0)
    min_range_m: float = Field(1.0, ge=0.0)
    mount_height_m: float = Field(1.73, gt=0.0)
    range_noise_m: float = Field(0.02, ge=0.0)
    dropout: float = Field(0.06, ge=0.0, lt=1.0)
    scan_rate_hz: float = Field(10.0, gt=0.0)
    motion_distortion: bool = True

    @model_validator(mode="before")
    @classmethod
    def _world_preset(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("world", "town") in WORLD_PRESETS:
            return {**WORLD_PRESETS[data["world"]], **data}
        return data

    @model_serializer(mode="wrap")
    def _dump(self, handler) -> dict:
        """Leave out the world fields at their defaults, so a town's dump (world.json) is as before they came."""
        d = handler(self)
        for k in ("world", "repeat_jitter"):
            if getattr(self, k) == type(self).model_fields[k].default:
                d.pop(k, None)
        return d
