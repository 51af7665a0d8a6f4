//! How fast a log opens and reads: the median over `--rounds` of opening it with the index
//! rebuilt from the records (`LogReader::open_verified`: every chunk decompressed, every
//! message header parsed), opening it from its summary (`LogReader::open`), and reading every
//! message's payload.
//!
//! ```text
//! cargo run --release -p stalefusion-logs --example read_speed -- <log.mcap> [rounds]
//! ```

use std::time::Instant;

use stalefusion_logs::LogReader;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let mut args = std::env::args().skip(1);
    let Some(path) = args.next() else {
        eprintln!("read_speed <log.mcap> [rounds]");
        std::process::exit(2);
    };
    let rounds: usize = args.next().and_then(|r| r.parse().ok()).unwrap_or(5).max(1);
    let fail = |e: stalefusion_logs::LogError| -> ! {
        eprintln!("{path}: {e}");
        std::process::exit(1)
    };
    let (mut verified, mut summary, mut payloads) = (Vec::new(), Vec::new(), Vec::new());
    let mut messages = 0;
    for _ in 0..rounds {
        let t = Instant::now();
        let r = LogReader::open_verified(&path).unwrap_or_else(|e| fail(e));
        verified.push(t.elapsed().as_secs_f64());
        drop(r);
        let t = Instant::now();
        let r = LogReader::open(&path).unwrap_or_else(|e| fail(e));
        summary.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        messages = 0;
        let mut bytes = 0usize;
        for topic in r.topics() {
            for e in r.topic_index(&topic.topic) {
                bytes += r.payload(e).unwrap_or_else(|e| fail(e)).len();
                messages += 1;
            }
        }
        std::hint::black_box(bytes);
        payloads.push(t.elapsed().as_secs_f64());
    }
    println!(
        "{path}: {messages} messages; median of {rounds}: open_verified {:.1} ms, open {:.1} ms, \
         every payload {:.1} ms",
        median(verified) * 1e3,
        median(summary) * 1e3,
        median(payloads) * 1e3
    );
}
