//! Writes the seed corpus of the `bag` fuzz target into `corpus/bag/`: the repository's real
//! bags and the crafted inputs of issue 28's findings (small versions: a fuzzer mutates small
//! inputs faster, and each finding's shape is the same at any size).

#[path = "../../../core/tests/support/crafted.rs"]
mod crafted;

fn main() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("corpus/bag");
    std::fs::create_dir_all(&dir).expect("corpus folder");
    let data = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/data");
    for name in ["kitti-0001.mcap", "kitti-0001-lz4.mcap", "kitti-0001-truncated.mcap", "unsupported.mcap"] {
        std::fs::copy(data.join(name), dir.join(name)).expect("copy a real bag");
    }
    let crafted: [(&str, Vec<u8>); 6] = [
        ("huge-record-length.mcap", crafted::huge_record_length()),
        ("large-record-claim.mcap", crafted::large_record_claim()),
        ("huge-record-in-zstd-chunk.mcap", crafted::huge_record_in_zstd_chunk()),
        ("zstd-bomb-collected.mcap", crafted::zstd_bomb(2_000, true)),
        ("zstd-bomb-uncollected.mcap", crafted::zstd_bomb(2_000, false)),
        ("shared-schema-name.mcap", crafted::shared_schema_name(256, 4096)),
    ];
    for (name, bytes) in crafted {
        std::fs::write(dir.join(name), bytes).expect("write a seed");
    }
    println!("{}", dir.display());
}
