//! A job's end-to-end throughput through the API beside the engine's own, on the same KITTI drive
//! with the same sigmas and seed as `examples/mc_bench` (run with `--release`).
//!
//! The real server runs in this process on port 0 with an empty store. The bench first runs the
//! engine alone on the drive (as `mc_bench` does: Gaussian, fast kernel, every step reported),
//! then submits the same simulation as a job — `POST /v1/jobs`, polled every 20 ms until it has
//! succeeded — which adds checkpoints, progress, the three models' predictions, the comparison
//! and the stored result. Both print sample-steps (one run × one step) per second of wall time
//! and per CPU-second of this process, and the job's share of the engine's rate.
//!
//! Usage: job_bench [runs=1000000] [oxts_dir]

use std::time::{Duration, Instant};

use driftcast::model::StepNoise;
use driftcast::sim::{McOutcome, McSetup, MonteCarloEngine, RunControl};
use serde_json::{json, Value};

#[path = "support/cpu.rs"]
mod cpu;
use cpu::cpu_seconds;

const DEFAULT_OXTS: &str = "../shared/data/kitti-oxts/2011_10_03_drive_0027_sync/oxts";
const SEED: u64 = 2027;

fn report(label: &str, sample_steps: u64, wall: f64, cpu: f64) -> (f64, f64) {
    let (rate, cpu_rate) = (sample_steps as f64 / wall, sample_steps as f64 / cpu.max(1e-9));
    println!(
        "{label:<8} sample_steps={sample_steps} wall={wall:.3}s cpu={cpu:.2}s  {:.1} M sample-steps/s wall, {:.1} M per CPU-second",
        rate / 1e6,
        cpu_rate / 1e6
    );
    (rate, cpu_rate)
}

#[tokio::main]
async fn main() {
    let args: Vec<String> = std::env::args().collect();
    let runs: u64 = args.get(1).map_or(1_000_000, |s| s.parse().expect("runs"));
    let dir = args.get(2).map_or(DEFAULT_OXTS, String::as_str);
    // The project's own KITTI reader (formats::kitti_oxts), as the API would read the drive.
    let traj = driftcast::formats::kitti_oxts::read_drive_dir(std::path::Path::new(dir)).expect("a KITTI drive folder");
    let noise = StepNoise { sigma_v: 0.01, sigma_theta: 0.0005, sigma_beta: 0.005 };
    println!("KITTI {dir}: {} steps; paper sigmas; {runs} runs; seed {SEED}; every step reported", traj.len());

    // The engine alone, as mc_bench runs it (the global rayon pool, as the job's engine uses).
    let setup = McSetup { runs, seed: SEED, report_every: 1, ..McSetup::default() };
    let engine = MonteCarloEngine::new(&traj, &noise, setup).expect("engine");
    let (t, cpu0) = (Instant::now(), cpu_seconds());
    let McOutcome::Finished(alone) = engine.run(RunControl::default()) else { panic!("not cancelled") };
    let engine_rate = report("engine", alone.sample_steps, t.elapsed().as_secs_f64(), cpu_seconds() - cpu0);
    drop(engine);

    // The same simulation as a job through the real server.
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let base = format!("http://{}", listener.local_addr().expect("address"));
    let data = tempfile::tempdir().expect("temporary folder");
    let mut config = driftcast::config::ServeConfig::defaults();
    config.data_dir = data.path().to_owned();
    tokio::spawn(driftcast::server::run(listener, config, std::future::pending()));
    let client = reqwest::Client::new();
    while client.get(format!("{base}/readyz")).send().await.map_or(true, |r| !r.status().is_success()) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let body = json!({
        "trajectory": {"v": traj.v, "theta": traj.theta, "beta": traj.beta},
        "initial_heading": traj.initial_heading,
        "noise": {"sigma_v": noise.sigma_v, "sigma_theta": noise.sigma_theta, "sigma_beta": noise.sigma_beta},
        "runs": runs,
        "seed": SEED,
    });
    let (t, cpu0) = (Instant::now(), cpu_seconds());
    let res = client.post(format!("{base}/v1/jobs")).json(&body).send().await.expect("submit");
    assert_eq!(res.status(), 202, "{}", res.text().await.unwrap_or_default());
    let id = res.json::<Value>().await.expect("job")["id"].as_str().expect("id").to_owned();
    let job = loop {
        let job: Value =
            client.get(format!("{base}/v1/jobs/{id}")).send().await.expect("get").json().await.expect("job");
        match job["status"].as_str() {
            Some("succeeded") => break job,
            Some("queued" | "running") => tokio::time::sleep(Duration::from_millis(20)).await,
            other => panic!("job ended {other:?}: {job}"),
        }
    };
    let (wall, cpu) = (t.elapsed().as_secs_f64(), cpu_seconds() - cpu0);
    let result = &job["result"];
    let sample_steps = result["sample_steps"].as_u64().expect("sample_steps");
    let job_rate = report("job", sample_steps, wall, cpu);
    // The same bits: the job's simulated moments are the engine's.
    let last = alone.moments.last().expect("a step");
    let var_x = result["monte_carlo"]["var_x"].as_array().and_then(|v| v.last()).and_then(Value::as_f64);
    assert_eq!(var_x, Some(last.var_x), "the job's last variance is the engine's");
    println!(
        "RESULT engine={:.1} job={:.1} (M sample-steps/s wall) job/engine={:.0} %; per CPU-second engine={:.1} job={:.1} job/engine={:.0} %",
        engine_rate.0 / 1e6,
        job_rate.0 / 1e6,
        100.0 * job_rate.0 / engine_rate.0,
        engine_rate.1 / 1e6,
        job_rate.1 / 1e6,
        100.0 * job_rate.1 / engine_rate.1
    );
}
