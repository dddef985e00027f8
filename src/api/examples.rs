//! Examples of the OpenAPI document, taken from a real KITTI drive (2011_09_26_drive_0001): the
//! first steps of `examples/requests/kitti-2011_09_26_drive_0001.json` converted to columnar
//! v/theta/beta, and the server's own answers to them. They live as JSON files in
//! `openapi/examples/`; `tests/api/examples.rs` checks them against the drive and the server,
//! and rewrites them with `DRIFTCAST_BLESS=1`.

use serde_json::Value;

fn parse(name: &str, text: &str) -> Value {
    serde_json::from_str(text).unwrap_or_else(|e| panic!("openapi/examples/{name}: {e}"))
}

macro_rules! example {
    ($fn:ident, $file:literal) => {
        pub fn $fn() -> Value {
            parse($file, include_str!(concat!("../../openapi/examples/", $file)))
        }
    };
}

example!(prediction_request, "prediction-request.json");
example!(prediction, "prediction.json");

/// The CSV answer to the same request (`Accept: text/csv`).
pub fn prediction_csv() -> Value {
    Value::String(include_str!("../../openapi/examples/prediction.csv").to_owned())
}
example!(job_request, "job-request.json");
example!(job_accepted, "job-accepted.json");
example!(job, "job.json");
example!(job_list, "job-list.json");
