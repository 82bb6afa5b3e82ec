//! What a collision check returns.

use crate::hand::actuators::SplitPolicy;
use crate::hand::geometry::LinkName;

/// The distance between two bodies.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairDistance {
    /// First body.
    pub a: LinkName,
    /// Second body.
    pub b: LinkName,
    /// Signed surface distance (m); negative = penetration depth.
    pub distance: f64,
}

/// Result of one configuration check.
#[derive(Debug, Clone, PartialEq)]
pub struct CollisionReport {
    /// Smallest signed distance over all checked pairs (m).
    pub min_distance: f64,
    /// The pair that achieves `min_distance`.
    pub closest_pair: (LinkName, LinkName),
    /// Every pair closer than the margin, in pair-table order.
    pub colliding_pairs: Vec<PairDistance>,
}

impl CollisionReport {
    /// True when at least one pair is closer than the margin.
    pub fn collides(&self) -> bool {
        !self.colliding_pairs.is_empty()
    }
}

/// Results for both ends of the J1/J2 split of an actuator configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct SplitReport {
    /// `J1 = J2 = J0/2`.
    pub equal: CollisionReport,
    /// `J2 = min(J0, pi/2)`, `J1 = J0 - J2`.
    pub middle_first: CollisionReport,
}

impl SplitReport {
    /// The report for one split end.
    pub fn get(&self, policy: SplitPolicy) -> &CollisionReport {
        match policy {
            SplitPolicy::Equal => &self.equal,
            SplitPolicy::MiddleFirst => &self.middle_first,
        }
    }

    /// The worse end: the smaller minimum distance (ties go to `Equal`). A
    /// colliding end always has the smaller minimum, so it is always chosen.
    pub fn worse(&self) -> (SplitPolicy, &CollisionReport) {
        if self.middle_first.min_distance < self.equal.min_distance {
            (SplitPolicy::MiddleFirst, &self.middle_first)
        } else {
            (SplitPolicy::Equal, &self.equal)
        }
    }

    /// True when either end collides.
    pub fn collides(&self) -> bool {
        self.equal.collides() || self.middle_first.collides()
    }
}
