//! The world generator's configuration: every knob with its default and its validation.

use super::WorldError;
use serde::{Deserialize, Serialize};

/// How moving agents (not the ego) move.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kinematics {
    /// Traffic: lane following with turns at intersections, car following (IDM), traffic
    /// signals, yielding, random stops; pedestrians on sidewalks, some crossing.
    #[default]
    Traffic,
    /// Every moving agent keeps the speed and heading it spawned with for the whole segment
    /// (straight lines, no interaction), so a constant-velocity label model is exact for it.
    /// The ego still drives normally.
    ConstantVelocity,
}

/// Configuration of the procedural world (roads, clutter, agents, ego).
///
/// Lengths are metres, speeds m/s, accelerations m/s², densities per 100 m of road side,
/// probabilities in `[0, 1]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldConfig {
    // --- Road layout -------------------------------------------------------------------
    /// Smallest distance between neighbouring parallel road centre lines (block pitch).
    pub block_size_min_m: f64,
    /// Largest distance between neighbouring parallel road centre lines.
    pub block_size_max_m: f64,
    /// Travel lanes per direction on every road.
    pub lanes_per_direction: u32,
    /// Width of one travel lane.
    pub lane_width_m: f64,
    /// Width of the parking lane along each kerb; 0 removes parking lanes and parked cars.
    pub parking_lane_width_m: f64,
    /// Width of the sidewalks (kerb to lot).
    pub sidewalk_width_m: f64,
    /// Kerb radius at intersection corners (also sets how wide cars turn).
    pub corner_radius_m: f64,
    /// Fraction of intersections with traffic signals (two phases, one per road axis); the
    /// others give priority to one road, whose crossing traffic stops and yields.
    pub signal_fraction: f64,
    /// Full signal cycle; each axis is green for half of it minus 4 s of amber and all-red.
    pub signal_cycle_s: f64,

    // --- Static clutter ----------------------------------------------------------------
    /// Clutter (buildings, poles, trees, parked cars) is only placed within this distance of
    /// the ego's route.
    pub clutter_radius_m: f64,
    /// Buildings per 100 m of block frontage.
    pub buildings_per_100m: f64,
    /// Lowest building height.
    pub building_height_min_m: f64,
    /// Highest building height.
    pub building_height_max_m: f64,
    /// Street lights and sign poles per 100 m of sidewalk.
    pub poles_per_100m: f64,
    /// Trees per 100 m of verge.
    pub trees_per_100m: f64,
    /// Parked cars per 100 m of parking lane (each is a labelled, static `Car`).
    pub parked_cars_per_100m: f64,

    // --- Moving agents -----------------------------------------------------------------
    /// How moving agents move.
    pub kinematics: Kinematics,
    /// Moving cars, spawned along the ego's route (fewer if there is no room).
    pub moving_cars: u32,
    /// Cyclists (bicycles and some motorcycles), riding at the kerb side of the road.
    pub cyclists: u32,
    /// Pedestrians on the sidewalks (walking, standing or crossing).
    pub pedestrians: u32,
    /// Agents spawn on roads and sidewalks within this distance of the ego's planned route.
    pub spawn_radius_m: f64,
    /// Lowest cruise (desired) speed of a moving car.
    pub car_speed_min_mps: f64,
    /// Highest cruise speed of a moving car; no car ever drives faster.
    pub car_speed_max_mps: f64,
    /// Lowest cruise speed of a cyclist.
    pub cyclist_speed_min_mps: f64,
    /// Highest cruise speed of a cyclist.
    pub cyclist_speed_max_mps: f64,
    /// Lowest walking speed.
    pub pedestrian_speed_min_mps: f64,
    /// Highest walking speed.
    pub pedestrian_speed_max_mps: f64,
    /// Fraction of pedestrians that stand still.
    pub pedestrian_standing_fraction: f64,
    /// Fraction of walking pedestrians that cross a road (at the next intersection) during the
    /// segment.
    pub pedestrian_crossing_fraction: f64,
    /// Probability that a car or cyclist turns at an intersection (cars change lanes to turn;
    /// cyclists keep to the kerb and only turn right).
    pub turn_probability: f64,
    /// Probability that a car or cyclist makes one unscheduled stop (1-6 s) in the segment.
    pub stop_probability: f64,
    /// Lateral acceleration that sets the speed through turns (`v = sqrt(a R)`).
    pub turn_lateral_accel_mps2: f64,

    // --- Ego -----------------------------------------------------------------------------
    /// The ego's cruise speed; it never drives faster.
    pub ego_max_speed_mps: f64,
    /// The ego's largest acceleration.
    pub ego_max_accel_mps2: f64,
    /// The ego's comfortable deceleration (harder only to avoid a collision).
    pub ego_comfort_decel_mps2: f64,
    /// Probability that the ego turns (left or right, changing lanes first if needed) at an
    /// intersection after its first one.
    pub ego_turn_probability: f64,
    /// The ego starts in the kerb-side lane 15-45 m before an intersection where its road has
    /// priority, and turns right there, so every segment has a turn with a real yaw rate in
    /// its first seconds.
    pub ego_first_turn: bool,
    /// Probability that the ego makes one unscheduled stop (1.5-5 s) after its first turn.
    pub ego_stop_probability: f64,
    /// Ego length (for collision avoidance and spawning).
    pub ego_length_m: f64,
    /// Ego width.
    pub ego_width_m: f64,
    /// Distance from the ego origin (rear axle) back to the rear bumper.
    pub ego_rear_overhang_m: f64,
}

impl Default for WorldConfig {
    fn default() -> Self {
        Self {
            block_size_min_m: 70.0,
            block_size_max_m: 110.0,
            lanes_per_direction: 2,
            lane_width_m: 3.5,
            parking_lane_width_m: 2.2,
            sidewalk_width_m: 3.0,
            corner_radius_m: 4.5,
            signal_fraction: 0.5,
            signal_cycle_s: 30.0,
            clutter_radius_m: 120.0,
            buildings_per_100m: 5.0,
            building_height_min_m: 6.0,
            building_height_max_m: 30.0,
            poles_per_100m: 2.5,
            trees_per_100m: 3.0,
            parked_cars_per_100m: 3.0,
            kinematics: Kinematics::Traffic,
            moving_cars: 20,
            cyclists: 4,
            pedestrians: 30,
            spawn_radius_m: 80.0,
            car_speed_min_mps: 8.0,
            car_speed_max_mps: 15.0,
            cyclist_speed_min_mps: 2.5,
            cyclist_speed_max_mps: 7.0,
            pedestrian_speed_min_mps: 0.8,
            pedestrian_speed_max_mps: 1.8,
            pedestrian_standing_fraction: 0.15,
            pedestrian_crossing_fraction: 0.25,
            turn_probability: 0.4,
            stop_probability: 0.15,
            turn_lateral_accel_mps2: 2.0,
            ego_max_speed_mps: 14.0,
            ego_max_accel_mps2: 2.5,
            ego_comfort_decel_mps2: 3.0,
            ego_turn_probability: 0.5,
            ego_first_turn: true,
            ego_stop_probability: 0.5,
            ego_length_m: 4.7,
            ego_width_m: 1.9,
            ego_rear_overhang_m: 1.0,
        }
    }
}

/// Largest number of agents of one kind: the traffic simulation compares every pair of agents
/// at every 10 ms step, so its cost grows with the square of the count.
const MAX_COUNT: u32 = 300;
/// Longest segment the generator simulates, seconds (trajectories are kept in memory at 100 Hz).
pub(crate) const MAX_DURATION_S: f64 = 600.0;

fn invalid(field: &'static str, reason: String) -> WorldError {
    WorldError::Invalid { field, reason }
}

fn in_range(field: &'static str, v: f64, lo: f64, hi: f64) -> Result<(), WorldError> {
    if v.is_finite() && (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(invalid(
            field,
            format!("must lie in [{lo}, {hi}] (got {v})"),
        ))
    }
}

fn ordered(
    lo_field: &'static str,
    lo: f64,
    hi_field: &'static str,
    hi: f64,
) -> Result<(), WorldError> {
    if lo <= hi {
        Ok(())
    } else {
        Err(invalid(
            hi_field,
            format!("must be >= `{lo_field}` ({lo}) (got {hi})"),
        ))
    }
}

impl WorldConfig {
    /// Half the road width, centre line to kerb.
    pub(crate) fn half_road(&self) -> f64 {
        self.lanes_per_direction as f64 * self.lane_width_m + self.parking_lane_width_m
    }

    /// Checks every field; the error names the first offending one (roads, clutter, traffic,
    /// ego, in that order).
    pub fn validate(&self) -> Result<(), WorldError> {
        self.validate_roads()?;
        self.validate_clutter()?;
        self.validate_traffic()?;
        self.validate_ego()
    }

    /// The road grid: lanes, parking, sidewalks, corners, blocks, signals.
    fn validate_roads(&self) -> Result<(), WorldError> {
        in_range("lane_width_m", self.lane_width_m, 2.0, 6.0)?;
        if !(1..=6).contains(&self.lanes_per_direction) {
            return Err(invalid(
                "lanes_per_direction",
                format!("must lie in [1, 6] (got {})", self.lanes_per_direction),
            ));
        }
        in_range("parking_lane_width_m", self.parking_lane_width_m, 0.0, 4.0)?;
        if self.parking_lane_width_m > 0.0 && self.parking_lane_width_m < 2.0 {
            return Err(invalid(
                "parking_lane_width_m",
                format!(
                    "must be 0 (no parking) or at least 2.0 (got {})",
                    self.parking_lane_width_m
                ),
            ));
        }
        in_range("sidewalk_width_m", self.sidewalk_width_m, 1.5, 10.0)?;
        in_range("corner_radius_m", self.corner_radius_m, 0.0, 30.0)?;
        // Pedestrians walk around corners on arcs concentric with the kerb: the arc inside
        // the sidewalk needs a positive radius.
        let min_corner = self.sidewalk_width_m / 2.0 + 1.0;
        if self.corner_radius_m < min_corner {
            return Err(invalid(
                "corner_radius_m",
                format!(
                    "must be >= sidewalk_width_m / 2 + 1 = {min_corner} (got {})",
                    self.corner_radius_m
                ),
            ));
        }
        range_pair(
            ("block_size_min_m", self.block_size_min_m),
            ("block_size_max_m", self.block_size_max_m),
            20.0,
            1000.0,
        )?;
        // Every road segment between two intersections needs some straight length.
        let min_block = 2.0 * (self.half_road() + self.corner_radius_m) + 20.0;
        if self.block_size_min_m < min_block {
            return Err(invalid(
                "block_size_min_m",
                format!(
                    "must be >= {min_block:.1} (2 x (half road width + corner radius) + 20 m) for these lanes \
                     (got {})",
                    self.block_size_min_m
                ),
            ));
        }
        in_range("signal_cycle_s", self.signal_cycle_s, 12.0, 600.0)
    }

    /// Buildings, poles, trees and parked cars.
    fn validate_clutter(&self) -> Result<(), WorldError> {
        in_range("clutter_radius_m", self.clutter_radius_m, 0.0, 2000.0)?;
        in_range("buildings_per_100m", self.buildings_per_100m, 0.0, 20.0)?;
        range_pair(
            ("building_height_min_m", self.building_height_min_m),
            ("building_height_max_m", self.building_height_max_m),
            2.0,
            500.0,
        )?;
        in_range("poles_per_100m", self.poles_per_100m, 0.0, 50.0)?;
        in_range("trees_per_100m", self.trees_per_100m, 0.0, 50.0)?;
        in_range("parked_cars_per_100m", self.parked_cars_per_100m, 0.0, 20.0)
    }

    /// The agents: counts, spawn radius, speeds and behaviour probabilities.
    fn validate_traffic(&self) -> Result<(), WorldError> {
        for (field, v) in [
            ("moving_cars", self.moving_cars),
            ("cyclists", self.cyclists),
            ("pedestrians", self.pedestrians),
        ] {
            if v > MAX_COUNT {
                return Err(invalid(field, format!("must be <= {MAX_COUNT} (got {v})")));
            }
        }
        in_range("spawn_radius_m", self.spawn_radius_m, 10.0, 2000.0)?;
        range_pair(
            ("car_speed_min_mps", self.car_speed_min_mps),
            ("car_speed_max_mps", self.car_speed_max_mps),
            0.5,
            40.0,
        )?;
        range_pair(
            ("cyclist_speed_min_mps", self.cyclist_speed_min_mps),
            ("cyclist_speed_max_mps", self.cyclist_speed_max_mps),
            0.5,
            20.0,
        )?;
        range_pair(
            ("pedestrian_speed_min_mps", self.pedestrian_speed_min_mps),
            ("pedestrian_speed_max_mps", self.pedestrian_speed_max_mps),
            0.1,
            4.0,
        )?;
        for (field, p) in [
            (
                "pedestrian_standing_fraction",
                self.pedestrian_standing_fraction,
            ),
            (
                "pedestrian_crossing_fraction",
                self.pedestrian_crossing_fraction,
            ),
            ("turn_probability", self.turn_probability),
            ("stop_probability", self.stop_probability),
            ("ego_turn_probability", self.ego_turn_probability),
            ("ego_stop_probability", self.ego_stop_probability),
            ("signal_fraction", self.signal_fraction),
        ] {
            in_range(field, p, 0.0, 1.0)?;
        }
        in_range(
            "turn_lateral_accel_mps2",
            self.turn_lateral_accel_mps2,
            0.5,
            10.0,
        )
    }

    /// The ego vehicle's limits and body.
    fn validate_ego(&self) -> Result<(), WorldError> {
        in_range("ego_max_speed_mps", self.ego_max_speed_mps, 1.0, 40.0)?;
        in_range("ego_max_accel_mps2", self.ego_max_accel_mps2, 0.3, 10.0)?;
        in_range(
            "ego_comfort_decel_mps2",
            self.ego_comfort_decel_mps2,
            0.5,
            10.0,
        )?;
        in_range("ego_length_m", self.ego_length_m, 2.0, 20.0)?;
        in_range("ego_width_m", self.ego_width_m, 1.0, self.lane_width_m)?;
        in_range(
            "ego_rear_overhang_m",
            self.ego_rear_overhang_m,
            0.0,
            self.ego_length_m / 2.0,
        )
    }
}

/// A `(min, max)` pair of fields: each in `[lo, hi]`, and `min <= max`.
fn range_pair(
    (lo_field, lo_v): (&'static str, f64),
    (hi_field, hi_v): (&'static str, f64),
    lo: f64,
    hi: f64,
) -> Result<(), WorldError> {
    in_range(lo_field, lo_v, lo, hi)?;
    in_range(hi_field, hi_v, lo, hi)?;
    ordered(lo_field, lo_v, hi_field, hi_v)
}
