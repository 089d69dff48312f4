//! Compact, lossless storage of traces: one blob per channel and chunk of rows.
//!
//! A chunk of `f64` samples is stored as
//!
//! 1. one header byte: the order n (0 to 10) of the predictor. Sample i is predicted by the
//!    polynomial through the n samples before it, extrapolated one step (n = 1: the previous
//!    sample; n = 2: linear; ...), and replaced by the difference of the IEEE-754 bit patterns of
//!    the sample and its prediction (wrapping, zigzag-mapped). A smooth signal sampled at 100 Hz
//!    is predicted to many significant bits, so its residuals have long runs of zero high bytes.
//!    The encoder picks the order whose residuals have the fewest significant bits;
//! 2. the residual words, byte-shuffled: all first bytes, then all second bytes, ...;
//! 3. compressed with zstd.
//!
//! Decoding reverses each step exactly, so every bit of every value (NaN payloads, -0.0, infinities)
//! comes back. The figure for a 70 s run at 100 Hz is measured by the test
//! `paper_run::a_paper_run_trace_fits_in_a_megabyte` below and reported in `docs/SERVICE.md`.

/// Name stored with every trace so a future format can coexist with this one.
pub const ENCODING: &str = "f64-polypredict-zigzag-shuffle8-zstd";

/// Rows per chunk: 8192 rows is 64 KiB of raw samples per channel, so a full-resolution read of a
/// 7001-row run touches one blob per channel, and long runs can still be read in ranges.
pub const DEFAULT_CHUNK_ROWS: usize = 8192;

/// zstd level. On the paper PID trace (its 30 stored channels, predicted and shuffled;
/// `cargo bench -p rovlab-server --bench trace_codec`, CPU time of one encode, 2026-12-17 under a
/// load of ~11): level 1 gives 425.3 kB in 2.22 ms, -1 430.8 kB (+1.3 %) in 1.80 ms, -3 442.6 kB
/// (+4.1 %) in 1.58 ms. The predictor has done most of the work. Level -1 was the trade while the
/// blobs went through SQLite's WAL and checkpoint (each byte copied twice on the writer's
/// thread); since a trace is a file written once by the worker (`store::trace_files`), -3 is:
/// at 06:45 under a load of ~3, two runs each, -1 1.77 / 1.80 ms, -3 1.55 / 1.53 ms, -5 1.67 /
/// 1.36 ms (454.4 kB, noisier). (A negative level changes the frames, not the format: blobs at
/// any level decode alike.)
const ZSTD_LEVEL: i32 = -3;

/// Predictors: the order of the polynomial extrapolation from previous samples (0: none,
/// 1: previous sample, 2: linear, 3: quadratic). Orders above 1 only pay off for smooth signals,
/// which is what a trace at 100 Hz mostly holds.
const MAX_ORDER: u8 = 10;
/// The predictor order is chosen on [`PROBE_WINDOWS`] windows of [`PROBE_WINDOW_ROWS`] rows
/// spread evenly over the chunk (the first at its start, the last at its end): 256 rows that see
/// the whole run, where the first 1024 rows (10 s of a paper run) cost four times as much to try
/// every order on and saw only its start.
const PROBE_WINDOWS: usize = 4;
const PROBE_WINDOW_ROWS: usize = 64;

#[derive(Debug, thiserror::Error)]
pub enum CodecError {
    #[error("empty chunk blob")]
    Empty,
    #[error("unknown predictor {0}")]
    UnknownPredictor(u8),
    #[error("zstd: {0}")]
    Zstd(#[from] std::io::Error),
    #[error("chunk holds {actual} bytes, expected {expected} for {rows} rows")]
    Length {
        actual: usize,
        expected: usize,
        rows: usize,
    },
}

/// One stored blob: `rows` samples of one channel starting at row `first_row`.
#[derive(Debug, Clone, PartialEq)]
pub struct EncodedChunk {
    pub channel: usize,
    pub chunk: usize,
    pub first_row: usize,
    pub rows: usize,
    pub data: Vec<u8>,
}

/// A whole trace, encoded. `columns` names every channel (a chunk's `channel` is its index there);
/// the channels named in `derived` have no chunks: they are rebuilt on read from the others
/// (`rovlab_sim::experiment::trace::derive_channels`).
#[derive(Debug, Clone, PartialEq)]
pub struct EncodedTrace {
    pub columns: Vec<String>,
    pub derived: Vec<String>,
    pub row_count: usize,
    pub chunk_rows: usize,
    pub chunks: Vec<EncodedChunk>,
}

impl EncodedTrace {
    /// Bytes of the samples as plain `f64`, derived channels included.
    pub fn raw_bytes(&self) -> usize {
        self.columns.len() * self.row_count * 8
    }

    /// Bytes of the stored blobs.
    pub fn stored_bytes(&self) -> usize {
        self.chunks.iter().map(|chunk| chunk.data.len()).sum()
    }
}

/// Encodes a column-major trace (`data[channel][row]`), leaving out the channels named in
/// `derived`. Channels shorter than the longest are stored with their own length: the codec does
/// not pad.
pub fn encode_trace<V: AsRef<[f64]>>(
    columns: &[String],
    data: &[V],
    chunk_rows: usize,
    derived: &[String],
) -> EncodedTrace {
    let chunk_rows = chunk_rows.max(1);
    let row_count = data.iter().map(|v| v.as_ref().len()).max().unwrap_or(0);
    let mut chunks = Vec::new();
    for (channel, values) in data.iter().map(AsRef::as_ref).enumerate() {
        if columns
            .get(channel)
            .is_some_and(|name| derived.contains(name))
        {
            continue;
        }
        for (chunk, samples) in values.chunks(chunk_rows).enumerate() {
            chunks.push(EncodedChunk {
                channel,
                chunk,
                first_row: chunk * chunk_rows,
                rows: samples.len(),
                data: encode_chunk(samples),
            });
        }
    }
    EncodedTrace {
        columns: columns.to_vec(),
        derived: derived.to_vec(),
        row_count,
        chunk_rows,
        chunks,
    }
}

/// Calls `function::<N>(args)` with the predictor's order `order` as the constant `N`, so each
/// order's loop is unrolled and vectorised.
macro_rules! with_order {
    ($order:expr, $function:ident, $($arg:expr),*) => {
        match $order {
            0 => $function::<0>($($arg),*),
            1 => $function::<1>($($arg),*),
            2 => $function::<2>($($arg),*),
            3 => $function::<3>($($arg),*),
            4 => $function::<4>($($arg),*),
            5 => $function::<5>($($arg),*),
            6 => $function::<6>($($arg),*),
            7 => $function::<7>($($arg),*),
            8 => $function::<8>($($arg),*),
            9 => $function::<9>($($arg),*),
            _ => $function::<10>($($arg),*),
        }
    };
}

/// Encodes one run of samples (see the module docs for the format).
pub fn encode_chunk(values: &[f64]) -> Vec<u8> {
    SCRATCH.with_borrow_mut(|scratch| {
        let Scratch {
            shuffled,
            compressed,
        } = scratch;
        shuffled.resize(values.len() * 8, 0);
        let order = choose_and_shuffle(values, shuffled);
        compressed.resize(zstd::zstd_safe::compress_bound(shuffled.len()), 0);
        let written = COMPRESSOR
            .with_borrow_mut(|compressor| {
                compressor.compress_to_buffer(&shuffled[..], &mut compressed[..])
            })
            .expect("zstd compression into a buffer of the bound cannot fail");
        // The header byte, then the frame: a blob of its exact size (the bound is ~4x larger).
        let mut blob = Vec::with_capacity(1 + written);
        blob.push(order);
        blob.extend_from_slice(&compressed[..written]);
        blob
    })
}

/// Buffers of one thread's encoder, reused from chunk to chunk: sized for the largest chunk it
/// has seen, so a worker allocates (and the kernel zero-fills) them once, not per chunk.
#[derive(Default)]
struct Scratch {
    shuffled: Vec<u8>,
    compressed: Vec<u8>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::default();
}

/// Picks the predictor (see [`probe_bits`]) and writes its byte-shuffled residuals into `out`
/// (`values.len() * 8` bytes); returns its order. Compiled twice: once for the CPU baseline and
/// once with AVX2 (chosen at run time), where the residual loops run four rows per instruction.
/// Both do the same IEEE arithmetic in the same order (Rust never fuses a multiply and an add),
/// so they write the same bytes.
fn choose_and_shuffle(values: &[f64], out: &mut [u8]) -> u8 {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        return unsafe { choose_and_shuffle_avx2(values, out) };
    }
    choose_and_shuffle_inline(values, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn choose_and_shuffle_avx2(values: &[f64], out: &mut [u8]) -> u8 {
    choose_and_shuffle_inline(values, out)
}

#[inline(always)]
fn choose_and_shuffle_inline(values: &[f64], out: &mut [u8]) -> u8 {
    // The predictor whose residuals have the fewest significant bits compresses best. Estimating
    // that on a sample of rows is much cheaper than compressing with every predictor (and,
    // measured on the paper runs, within 2.5% of choosing by compressed size).
    // Plain loops, no closures: a closure is compiled for the CPU baseline, not for AVX2.
    let mut best = (u64::MAX, 0);
    for order in 0..=MAX_ORDER {
        let bits = with_order!(order, probe_bits, values);
        if bits < best.0 {
            best = (bits, order);
        }
    }
    with_order!(best.1, shuffle_residuals, values, out);
    best.1
}

/// Significant bits of the residuals of the predictor of order `N` on the probe windows (see
/// [`PROBE_WINDOWS`]). A window after the start is predicted from the samples before it, as the
/// encoder predicts it.
#[inline(always)]
fn probe_bits<const N: usize>(values: &[f64]) -> u64 {
    let mut words = [0u64; PROBE_WINDOW_ROWS];
    let n = values.len();
    let mut bits = 0;
    if n <= PROBE_WINDOWS * PROBE_WINDOW_ROWS {
        for start in (0..n).step_by(PROBE_WINDOW_ROWS) {
            let rows = PROBE_WINDOW_ROWS.min(n - start);
            bits += window_bits::<N>(values, start, &mut words[..rows]);
        }
    } else {
        let last_start = n - PROBE_WINDOW_ROWS;
        for window in 0..PROBE_WINDOWS {
            let start = window * last_start / (PROBE_WINDOWS - 1);
            bits += window_bits::<N>(values, start, &mut words);
        }
    }
    bits
}

/// Significant bits of the residuals of rows `start..start + words.len()` (`words` is scratch).
#[inline(always)]
fn window_bits<const N: usize>(values: &[f64], start: usize, words: &mut [u64]) -> u64 {
    residual_words::<N>(values, start, words);
    let mut bits = 0;
    for word in words.iter() {
        bits += u64::from(64 - word.leading_zeros());
    }
    bits
}

thread_local! {
    /// One zstd context per thread, reused for every chunk it encodes: creating a context for
    /// each chunk cost as much as compressing it (`ZSTD_createCCtx`, 2% of the whole throughput
    /// bench's CPU in `perf`). A reused context at the same level writes the same frame.
    static COMPRESSOR: std::cell::RefCell<zstd::bulk::Compressor<'static>> = std::cell::RefCell::new(
        zstd::bulk::Compressor::new(ZSTD_LEVEL).expect("a zstd context at a valid level"),
    );
}

/// Decodes a blob written by [`encode_chunk`] holding `rows` samples.
pub fn decode_chunk(blob: &[u8], rows: usize) -> Result<Vec<f64>, CodecError> {
    let (&order, compressed) = blob.split_first().ok_or(CodecError::Empty)?;
    if order > MAX_ORDER {
        return Err(CodecError::UnknownPredictor(order));
    }
    let expected = rows * 8;
    let bytes = zstd::bulk::decompress(compressed, expected)?;
    if bytes.len() != expected {
        return Err(CodecError::Length {
            actual: bytes.len(),
            expected,
            rows,
        });
    }
    let words = unshuffle(&bytes, rows);
    let mut values: Vec<f64> = Vec::with_capacity(rows);
    for (i, word) in words.into_iter().enumerate() {
        let predicted = predict(&values, i, order);
        values.push(f64::from_bits(
            predicted.to_bits().wrapping_add(unzigzag(word)),
        ));
    }
    Ok(values)
}

/// The prediction of sample `i` from the samples before it: polynomial extrapolation of the
/// given order, with fewer terms at the start. Plain IEEE arithmetic, so encoder and decoder
/// compute the same bits.
fn predict(values: &[f64], i: usize, order: u8) -> f64 {
    let order = (order as usize).min(i);
    let mut prediction = 0.0;
    for k in 1..order + 1 {
        prediction += EXTRAPOLATION[order][k] * values[i - k];
    }
    prediction
}

/// `EXTRAPOLATION[n][k] = (-1)^(k+1) C(n, k)`: the polynomial of degree n-1 through the last n
/// samples, evaluated one step ahead.
const EXTRAPOLATION: [[f64; MAX_ORDER as usize + 1]; MAX_ORDER as usize + 1] = {
    let mut table = [[0.0; MAX_ORDER as usize + 1]; MAX_ORDER as usize + 1];
    let mut n = 1;
    while n <= MAX_ORDER as usize {
        let mut binomial = 1.0; // C(n, 0)
        let mut k = 1;
        while k <= n {
            binomial = binomial * (n + 1 - k) as f64 / k as f64;
            table[n][k] = if k % 2 == 1 { binomial } else { -binomial };
            k += 1;
        }
        n += 1;
    }
    table
};

/// Each sample's bit pattern minus its prediction's (wrapping), zigzag-mapped so small
/// differences of either sign have zero high bytes.
#[cfg(test)]
fn residuals(values: &[f64], order: u8) -> Vec<u64> {
    let mut words = vec![0; values.len()];
    for start in (0..values.len()).step_by(SHUFFLE_BLOCK) {
        let end = (start + SHUFFLE_BLOCK).min(values.len());
        with_order!(order, residual_words, values, start, &mut words[start..end]);
    }
    words
}

/// [`residuals`] byte-shuffled (see [`shuffle`]) into `out`. The words of [`SHUFFLE_BLOCK`] rows
/// at a time are computed on the stack, then eight at a time transposed as an 8×8 byte matrix
/// ([`transpose_bytes`]) so that each plane gets one 8-byte store per eight rows: writing the
/// planes a byte at a time (a shift and a narrowing per byte, even vectorised) cost as much as
/// the prediction in `perf`.
#[inline(always)]
fn shuffle_residuals<const N: usize>(values: &[f64], out: &mut [u8]) {
    let n = values.len();
    debug_assert_eq!(out.len(), n * 8);
    let mut block = [0u64; SHUFFLE_BLOCK];
    for first in (0..n).step_by(SHUFFLE_BLOCK) {
        let words = &mut block[..SHUFFLE_BLOCK.min(n - first)];
        residual_words::<N>(values, first, words);
        let whole = words.len() / 8 * 8;
        for (group, eight) in words[..whole].chunks_exact(8).enumerate() {
            let mut rows: [u64; 8] = eight.try_into().expect("eight words");
            transpose_bytes(&mut rows);
            let at = first + 8 * group;
            for (k, plane) in rows.iter().enumerate() {
                out[k * n + at..k * n + at + 8].copy_from_slice(&plane.to_le_bytes());
            }
        }
        for (k, plane) in out.chunks_exact_mut(n).enumerate() {
            let shift = 8 * k as u32;
            let tail = &mut plane[first + whole..first + words.len()];
            for (byte, word) in tail.iter_mut().zip(&words[whole..]) {
                *byte = (word >> shift) as u8;
            }
        }
    }
}

/// Transposes the 8×8 byte matrix whose row i is `rows[i]` (byte k little-endian: column k), so
/// that afterwards `rows[k]` holds byte k of every former row, in row order. Three rounds of
/// masked swaps: 1-byte, 2-byte and 4-byte blocks.
#[inline(always)]
fn transpose_bytes(rows: &mut [u64; 8]) {
    #[inline(always)]
    fn swap(rows: &mut [u64; 8], a: usize, b: usize, shift: u32, mask: u64) {
        let t = ((rows[a] >> shift) ^ rows[b]) & mask;
        rows[b] ^= t;
        rows[a] ^= t << shift;
    }
    for a in [0, 2, 4, 6] {
        swap(rows, a, a + 1, 8, 0x00FF_00FF_00FF_00FF);
    }
    for a in [0, 1, 4, 5] {
        swap(rows, a, a + 2, 16, 0x0000_FFFF_0000_FFFF);
    }
    for a in [0, 1, 2, 3] {
        swap(rows, a, a + 4, 32, 0x0000_0000_FFFF_FFFF);
    }
}

/// Rows whose residual words [`shuffle_residuals`] holds at a time (2 KiB of stack).
const SHUFFLE_BLOCK: usize = 256;

/// The residual words of rows `start..start + words.len()` of `values` under the predictor of
/// order `N` (the rows before `start` are its history). The arithmetic is [`predict`]'s, term by
/// term, so the bits are the same; past the first `N` rows every row is predicted the same way,
/// so that loop unrolls over `k` and vectorises over the rows.
#[inline(always)]
fn residual_words<const N: usize>(values: &[f64], start: usize, words: &mut [u64]) {
    let end = start + words.len();
    let head = N.clamp(start, end) - start;
    let (head_words, body) = words.split_at_mut(head);
    for (i, word) in (start..).zip(head_words) {
        *word = residual(values[i], predict(values, i, N as u8));
    }
    if body.is_empty() {
        return;
    }
    let coefficients = &EXTRAPOLATION[N];
    let history = &values[start + head - N..end];
    assert_eq!(history.len(), body.len() + N);
    for (j, word) in body.iter_mut().enumerate() {
        let mut prediction = 0.0;
        // `1..N + 1`, not `1..=N`: an inclusive range kept this loop from unrolling (a third of
        // the encoder's time in `perf`).
        for k in 1..N + 1 {
            prediction += coefficients[k] * history[j + N - k];
        }
        *word = residual(history[j + N], prediction);
    }
}

#[inline(always)]
fn residual(value: f64, prediction: f64) -> u64 {
    zigzag(value.to_bits().wrapping_sub(prediction.to_bits()))
}

fn zigzag(difference: u64) -> u64 {
    let signed = difference as i64;
    ((signed << 1) ^ (signed >> 63)) as u64
}

fn unzigzag(word: u64) -> u64 {
    ((word >> 1) as i64 ^ -((word & 1) as i64)) as u64
}

/// [`shuffle_residuals`] of the predictor of `order`, on the CPU baseline.
#[cfg(test)]
fn shuffled_residuals(values: &[f64], order: u8) -> Vec<u8> {
    let mut out = vec![0; values.len() * 8];
    with_order!(order, shuffle_residuals, values, &mut out);
    out
}

/// Byte plane `k` (little-endian byte `k` of every word) is stored contiguously.
#[cfg(test)]
fn shuffle(words: &[u64]) -> Vec<u8> {
    let n = words.len();
    let mut out = vec![0u8; n * 8];
    for (i, word) in words.iter().enumerate() {
        for (k, byte) in word.to_le_bytes().into_iter().enumerate() {
            out[k * n + i] = byte;
        }
    }
    out
}

fn unshuffle(bytes: &[u8], n: usize) -> Vec<u64> {
    (0..n)
        .map(|i| {
            let mut word = [0u8; 8];
            for (k, byte) in word.iter_mut().enumerate() {
                *byte = bytes[k * n + i];
            }
            u64::from_le_bytes(word)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn same_bits(a: &[f64], b: &[f64]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
    }

    /// The residuals by [`predict`], one sample at a time.
    fn definition(values: &[f64], order: u8) -> Vec<u64> {
        (0..values.len())
            .map(|i| {
                zigzag(
                    values[i]
                        .to_bits()
                        .wrapping_sub(predict(values, i, order).to_bits()),
                )
            })
            .collect()
    }

    #[test]
    fn the_byte_transpose_moves_byte_k_of_row_i_to_byte_i_of_row_k() {
        let mut rows: [u64; 8] = std::array::from_fn(|i| {
            u64::from_le_bytes(std::array::from_fn(|k| (16 * i + k) as u8))
        });
        transpose_bytes(&mut rows);
        for (k, row) in rows.iter().enumerate() {
            let expected: [u8; 8] = std::array::from_fn(|i| (16 * i + k) as u8);
            assert_eq!(row.to_le_bytes(), expected, "row {k}");
        }
    }

    #[test]
    fn the_unrolled_predictors_give_the_bits_of_the_definition() {
        let values: Vec<f64> = (0..500)
            .map(|i| (i as f64 * 0.01).sin() * 3.0 + if i % 97 == 0 { f64::NAN } else { 0.0 })
            .collect();
        for order in 0..=MAX_ORDER {
            let definition = definition(&values, order);
            assert_eq!(residuals(&values, order), definition, "order {order}");
            assert_eq!(
                shuffled_residuals(&values, order),
                shuffle(&definition),
                "order {order}"
            );
            assert_eq!(
                residuals(&values[..3], order).len(),
                3,
                "shorter than the order"
            );
        }
    }

    /// The encoder's own path (vectorised where the CPU allows) writes the definition's bytes,
    /// whatever the length: under a block, several blocks and a partial one, shorter than the
    /// order.
    #[test]
    fn the_dispatched_encoder_writes_the_shuffled_definition() {
        for n in [0, 1, 3, 11, 64, 255, 256, 257, 700, 7001] {
            for signal in [
                (0..n)
                    .map(|i| (i as f64 * 0.013).sin() * 2.0)
                    .collect::<Vec<f64>>(),
                (0..n).map(|i| ((i * 7919) % 1013) as f64 / 7.0).collect(),
                (0..n)
                    .map(|i| if i % 5 == 0 { -0.0 } else { 1e300 * i as f64 })
                    .collect(),
            ] {
                let mut out = vec![0xAA; n * 8];
                let order = choose_and_shuffle(&signal, &mut out);
                assert_eq!(
                    out,
                    shuffle(&definition(&signal, order)),
                    "{n} rows, order {order}"
                );
            }
        }
    }

    /// Significant bits of the residuals of `order` over every row of `values`.
    fn all_rows_bits(values: &[f64], order: u8) -> u64 {
        residuals(values, order)
            .iter()
            .map(|w| u64::from(64 - w.leading_zeros()))
            .sum()
    }

    #[test]
    fn the_probe_picks_an_order_nearly_as_good_as_trying_every_row() {
        let smooth: Vec<f64> = (0..7001).map(|i| (i as f64 * 0.002).sin() * 4.0).collect();
        let rough: Vec<f64> = (0..7001)
            .map(|i| ((i * 7919) % 1013) as f64 / 7.0)
            .collect();
        // Still for its first 2000 rows, then a smooth manoeuvre: a probe of the start alone
        // would pick the order of a constant.
        let late: Vec<f64> = (0..7001)
            .map(|i| match i {
                0..2000 => 1.5,
                _ => 1.5 + ((i - 2000) as f64 * 0.003).sin() * 0.7,
            })
            .collect();
        let short: Vec<f64> = (0..100).map(|i| (i as f64 * 0.05).cos()).collect();
        for (name, values) in [
            ("smooth", &smooth),
            ("rough", &rough),
            ("late", &late),
            ("short", &short),
        ] {
            let chosen = encode_chunk(values)[0];
            let best = (0..=MAX_ORDER)
                .map(|order| all_rows_bits(values, order))
                .min()
                .unwrap();
            let bits = all_rows_bits(values, chosen);
            assert!(
                bits as f64 <= best as f64 * 1.05,
                "{name}: order {chosen} has {bits} bits, the best {best}"
            );
        }
    }

    #[test]
    fn a_reused_zstd_context_writes_the_frame_of_a_fresh_one() {
        let smooth: Vec<f64> = (0..5000).map(|i| (i as f64 * 0.003).cos()).collect();
        let rough: Vec<f64> = (0..3000)
            .map(|i| ((i * 7919) % 1013) as f64 / 7.0)
            .collect();
        for values in [&smooth, &rough, &smooth] {
            let blob = encode_chunk(values);
            let order = blob[0];
            let fresh =
                zstd::bulk::compress(&shuffled_residuals(values, order), ZSTD_LEVEL).unwrap();
            assert_eq!(&blob[1..], &fresh[..]);
            assert!(same_bits(
                &decode_chunk(&blob, values.len()).unwrap(),
                values
            ));
        }
    }

    /// Blobs stored before the level became negative (level 1 frames, the same format) decode
    /// to the bit.
    #[test]
    fn blobs_compressed_at_the_former_level_decode_exactly() {
        let values: Vec<f64> = (0..7001).map(|i| (i as f64 * 0.004).sin() * 0.3).collect();
        let order = encode_chunk(&values)[0];
        let mut blob = vec![order];
        blob.extend(zstd::bulk::compress(&shuffled_residuals(&values, order), 1).unwrap());
        assert_ne!(
            blob,
            encode_chunk(&values),
            "a level 1 frame differs from the new one"
        );
        assert!(same_bits(
            &decode_chunk(&blob, values.len()).unwrap(),
            &values
        ));
    }

    #[test]
    fn every_bit_of_awkward_values_survives() {
        let values = vec![
            0.0,
            -0.0,
            f64::NAN,
            f64::from_bits(0x7ff8_dead_beef_0001),
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::MIN_POSITIVE,
            f64::MAX,
            1e-310,
            std::f64::consts::PI,
        ];
        let blob = encode_chunk(&values);
        assert!(same_bits(
            &decode_chunk(&blob, values.len()).unwrap(),
            &values
        ));
    }

    #[test]
    fn an_empty_chunk_round_trips() {
        let blob = encode_chunk(&[]);
        assert!(decode_chunk(&blob, 0).unwrap().is_empty());
    }

    #[test]
    fn a_trace_is_split_into_chunks_per_channel_and_decodes_exactly() {
        let t: Vec<f64> = (0..20_001).map(|i| i as f64 * 0.01).collect();
        let x: Vec<f64> = t
            .iter()
            .map(|t| (0.3 * t).sin() * 5.0 + 1e-9 * t * t)
            .collect();
        let columns = vec!["t".to_string(), "x".to_string()];
        let encoded = encode_trace(&columns, &[t.clone(), x.clone()], 8192, &[]);
        assert_eq!(encoded.row_count, 20_001);
        assert_eq!(encoded.chunks.len(), 6);
        for (channel, original) in [&t, &x].into_iter().enumerate() {
            let decoded: Vec<f64> = encoded
                .chunks
                .iter()
                .filter(|chunk| chunk.channel == channel)
                .flat_map(|chunk| decode_chunk(&chunk.data, chunk.rows).unwrap())
                .collect();
            assert!(same_bits(&decoded, original));
        }
        assert!(
            encoded.stored_bytes() * 2 < encoded.raw_bytes(),
            "smooth signals must compress"
        );
    }

    #[test]
    fn a_blob_with_the_wrong_row_count_is_an_error_not_garbage() {
        let blob = encode_chunk(&[1.0, 2.0, 3.0]);
        assert!(decode_chunk(&blob, 4).is_err());
        assert!(matches!(
            decode_chunk(&[200, 0], 1),
            Err(CodecError::UnknownPredictor(200))
        ));
        assert!(matches!(decode_chunk(&[], 1), Err(CodecError::Empty)));
    }
}

/// The figure the issue asks for, on the real thing: the paper's PID run (70 s at 100 Hz).
#[cfg(test)]
mod paper_run {
    use super::*;

    #[test]
    fn every_paper_run_trace_is_stored_compactly() {
        for controller in rovlab_sim::experiment::presets::PAPER_CONTROLLERS {
            let scenario =
                rovlab_sim::experiment::presets::preset("paper", Some(controller), None).unwrap();
            // As the worker records and stores it: without the derived channels.
            let recording = rovlab_sim::Recording::StoredChannels;
            let result = rovlab_sim::run_recording(&scenario, &mut |_| false, recording).unwrap();
            let (columns, data, derived) = crate::worker::stored_columns(&scenario, &result.trace);
            assert_eq!(
                derived,
                rovlab_sim::experiment::trace::DERIVED_CHANNELS,
                "{controller}"
            );
            assert_eq!(
                columns,
                rovlab_sim::experiment::trace::trace_columns(),
                "{controller}"
            );
            let encoded = encode_trace(&columns, &data, DEFAULT_CHUNK_ROWS, &derived);
            println!(
                "paper {controller} trace: {} bytes stored of {} ({:.2}x; {} channels stored, {} derived on read)",
                encoded.stored_bytes(),
                encoded.raw_bytes(),
                encoded.raw_bytes() as f64 / encoded.stored_bytes() as f64,
                encoded.columns.len() - encoded.derived.len(),
                encoded.derived.len(),
            );
            assert!(
                encoded.stored_bytes() <= 1_000_000,
                "{controller}: {} bytes",
                encoded.stored_bytes()
            );
        }
    }

    #[test]
    fn a_paper_run_trace_fits_in_a_megabyte() {
        let scenario = rovlab_sim::experiment::presets::preset("paper", Some("pid"), None).unwrap();
        let result = rovlab_sim::run(&scenario).unwrap();
        let trace = &result.trace;
        assert_eq!(
            trace.data[0].len(),
            7001,
            "70 s at 100 Hz, both ends included"
        );
        let started = std::time::Instant::now();
        let (columns, data, derived) = crate::worker::stored_columns(&scenario, trace);
        let encoded = encode_trace(&columns, &data, DEFAULT_CHUNK_ROWS, &derived);
        let elapsed = started.elapsed();
        println!(
            "paper PID trace: {} channels x {} rows, {} bytes raw, {} bytes stored ({:.2}x), encoded in {elapsed:?}",
            trace.columns.len(),
            encoded.row_count,
            encoded.raw_bytes(),
            encoded.stored_bytes(),
            encoded.raw_bytes() as f64 / encoded.stored_bytes() as f64,
        );
        assert!(
            encoded.stored_bytes() <= 1_000_000,
            "{} bytes",
            encoded.stored_bytes()
        );
        for chunk in &encoded.chunks {
            let decoded = decode_chunk(&chunk.data, chunk.rows).unwrap();
            let original =
                &trace.data[chunk.channel][chunk.first_row..chunk.first_row + chunk.rows];
            assert!(
                decoded
                    .iter()
                    .zip(original)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "lossless"
            );
        }
    }
}
