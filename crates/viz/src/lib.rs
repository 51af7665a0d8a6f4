//! Pictures of stalefusion data: camera images with projected LiDAR points and boxes (the
//! paper's Figure 1), staleness histograms on arrival (Figure 2), charts. Reads logs through
//! `logs`; writes PNG. No system font libraries: the font is embedded.

pub mod curves;
pub mod draw;
pub mod plot;
pub mod profile;
pub mod show;
