//! Object classes, in the fixed order of the paper's table.

use serde::{Deserialize, Serialize};

/// An object class. The order (`Car`, `Cyc`, `Ped`) is fixed and is the class index everywhere.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Class {
    /// Passenger cars, vans, trucks.
    Car,
    /// Bicyclists and motorcyclists.
    Cyc,
    /// Pedestrians.
    Ped,
}

impl Class {
    /// All classes in index order.
    pub const ALL: [Class; 3] = [Class::Car, Class::Cyc, Class::Ped];

    /// The class index (0, 1, 2).
    pub fn index(self) -> usize {
        self as usize
    }

    /// The name used in logs, configs and tables.
    pub fn name(self) -> &'static str {
        match self {
            Class::Car => "Car",
            Class::Cyc => "Cyc",
            Class::Ped => "Ped",
        }
    }

    /// Parses a class name as written by [`Class::name`] (case-insensitive).
    pub fn from_name(name: &str) -> Option<Class> {
        Class::ALL
            .into_iter()
            .find(|c| c.name().eq_ignore_ascii_case(name))
    }
}

impl std::fmt::Display for Class {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_in_order() {
        for (i, c) in Class::ALL.into_iter().enumerate() {
            assert_eq!(c.index(), i);
            assert_eq!(Class::from_name(c.name()), Some(c));
        }
        assert_eq!(Class::from_name("ped"), Some(Class::Ped));
        assert_eq!(Class::from_name("truck"), None);
    }
}
