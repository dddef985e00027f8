//! driftcast: exact error moments of dead reckoning, as a library and a service.
pub mod formats;
pub mod model;
pub mod sim;
