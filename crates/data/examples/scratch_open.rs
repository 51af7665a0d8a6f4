use stalefusion_logs::LogReader;
use std::time::Instant;
fn main() {
    let p = std::env::args().nth(1).unwrap();
    let t = Instant::now();
    let r = LogReader::open(&p).unwrap();
    eprintln!("open {:?} {:?}", t.elapsed(), r.index_source());
    let t = Instant::now();
    let n = r.ego_track().len();
    eprintln!(
        "ego_track {:?} ({n} poses, {} chunks)",
        t.elapsed(),
        r.chunks_decompressed()
    );
    let t = Instant::now();
    for c in r.cameras() {
        r.camera_info(&c).unwrap();
    }
    eprintln!("camera_info {:?}", t.elapsed());
    let t = Instant::now();
    let cfg = stalefusion_data::SampleConfig::default();
    let ds = stalefusion_data::Dataset::open(&[&p], cfg).unwrap();
    eprintln!("dataset open {:?} {}", t.elapsed(), ds.len());
}
