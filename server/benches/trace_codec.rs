//! Trace encoding (issue 14 "Throughput"): `cargo bench -p rovlab-server --bench trace_codec`.
//!
//! Encodes the paper PID run's trace (its stored channels, 7001 rows each) as a worker does after
//! every full run, over and over on one thread, and prints the CPU time of one encode (the thread's
//! own clock, so other processes on the machine do not count), the stored bytes, and the time to
//! decode it all again. Every round trip is checked bit for bit before timing.
//!
//! `ROVLAB_BENCH_QUICK=1` encodes 50 times instead of 400.

use std::time::Duration;

use rovlab_server::trace_codec::{DEFAULT_CHUNK_ROWS, decode_chunk, encode_trace};
use rovlab_sim::experiment::presets::preset;
use rovlab_sim::experiment::trace::DERIVED_CHANNELS;

/// CPU time of the calling thread.
fn thread_cpu() -> Duration {
    let mut now = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a plain system call writing into the timespec it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut now) };
    Duration::new(now.tv_sec as u64, now.tv_nsec as u32)
}

fn median(mut samples: Vec<Duration>) -> Duration {
    samples.sort();
    samples[samples.len() / 2]
}

fn main() {
    let rounds = if std::env::var_os("ROVLAB_BENCH_QUICK").is_some() {
        50
    } else {
        400
    };
    let scenario = preset("paper", Some("pid"), None).unwrap();
    let trace = rovlab_sim::run(&scenario).unwrap().trace;
    let derived: Vec<String> = DERIVED_CHANNELS.iter().map(|s| s.to_string()).collect();
    let encode = || encode_trace(&trace.columns, &trace.data, DEFAULT_CHUNK_ROWS, &derived);
    let encoded = encode();
    for chunk in &encoded.chunks {
        let decoded = decode_chunk(&chunk.data, chunk.rows).unwrap();
        let original = &trace.data[chunk.channel][chunk.first_row..chunk.first_row + chunk.rows];
        assert!(
            decoded
                .iter()
                .zip(original)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "lossless"
        );
    }
    let mut encodes = Vec::with_capacity(rounds);
    let mut decodes = Vec::with_capacity(rounds);
    for _ in 0..rounds {
        let started = thread_cpu();
        let again = std::hint::black_box(encode());
        encodes.push(thread_cpu() - started);
        assert_eq!(again.stored_bytes(), encoded.stored_bytes());
        let started = thread_cpu();
        for chunk in &again.chunks {
            std::hint::black_box(decode_chunk(&chunk.data, chunk.rows).unwrap());
        }
        decodes.push(thread_cpu() - started);
    }
    println!(
        "paper PID trace ({} channels stored x {} rows, {:.1} kB raw): encode {:.3} ms CPU, decode {:.3} ms CPU (medians of {rounds}); {:.1} kB stored ({:.2}x)",
        encoded.columns.len() - encoded.derived.len(),
        encoded.row_count,
        encoded.raw_bytes() as f64 / 1e3,
        median(encodes).as_secs_f64() * 1e3,
        median(decodes).as_secs_f64() * 1e3,
        encoded.stored_bytes() as f64 / 1e3,
        encoded.raw_bytes() as f64 / encoded.stored_bytes() as f64,
    );
}
