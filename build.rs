//! Rebuild when anything under `static/` changes, files added or removed included: rust-embed
//! embeds the folder, but cargo only tracks the files it saw at the last build.
fn main() {
    println!("cargo:rerun-if-changed=static");
    println!("cargo:rerun-if-changed=examples/requests/kitti-2011_09_26_drive_0001.json");
}
