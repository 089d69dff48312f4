//! Min/max downsampling that keeps stored samples: one rule, two ways of bucketing.
//!
//! Rows are grouped into consecutive buckets; each bucket keeps its first and last row and, in
//! every channel, the rows holding its minimum and maximum, deduplicated and in their original
//! order (the M4 aggregation of Jugel et al., 2014). Only whole rows are kept, so every value
//! returned is a sample at its own time and peaks survive any reduction.
//!
//! - [`downsample_rows`] serves a trace: rows bucketed by index, as many buckets as fit a row
//!   budget (the server's `max_points`).
//! - [`downsample_min_max`] draws a line: samples bucketed by pixel column of a time range.

/// The rows to keep of `channels` (all of one length) so that at most `max_rows` remain, in
/// ascending order, the first and last row always among them. Every row is kept when there are
/// at most `max_rows`.
///
/// The number of buckets is the largest (found by bisection) whose selection fits `max_rows`:
/// each bucket adds its first and last row plus the extremes of each channel inside it. What is
/// left of the budget is then filled with rows evenly spaced among those not chosen, so a longer
/// trace gives exactly `max_rows` rows.
pub fn downsample_rows(channels: &[&[f64]], max_rows: usize) -> Vec<usize> {
    let rows = channels.iter().map(|c| c.len()).min().unwrap_or(0);
    if rows <= max_rows {
        return (0..rows).collect();
    }
    if max_rows < 2 {
        return (0..max_rows.min(rows)).collect();
    }
    let select =
        |buckets: usize| extreme_rows((0..rows).map(|row| (row, row * buckets / rows)), channels);
    let (mut fits, mut too_many) = (1, max_rows / 2 + 1);
    let mut best = select(1);
    if best.len() > max_rows {
        return thin_keeping_ends(best, max_rows);
    }
    while too_many - fits > 1 {
        let middle = fits + (too_many - fits) / 2;
        let selection = select(middle);
        if selection.len() <= max_rows {
            fits = middle;
            best = selection;
        } else {
            too_many = middle;
        }
    }
    fill_evenly(best, rows, max_rows)
}

/// `chosen` (ascending rows of `0..rows`) topped up to `max_rows` with rows evenly spaced among
/// the others.
fn fill_evenly(chosen: Vec<usize>, rows: usize, max_rows: usize) -> Vec<usize> {
    let missing = max_rows.saturating_sub(chosen.len());
    if missing == 0 {
        return chosen;
    }
    let mut taken = vec![false; rows];
    for &row in &chosen {
        taken[row] = true;
    }
    let others: Vec<usize> = (0..rows).filter(|&row| !taken[row]).collect();
    let missing = missing.min(others.len());
    for k in 0..missing {
        taken[others[(2 * k + 1) * others.len() / (2 * missing)]] = true;
    }
    (0..rows).filter(|&row| taken[row]).collect()
}

/// Reduces the points `(time[i], values[i])` to at most four per pixel column, without losing a
/// peak: the samples are split into `buckets` equal intervals of `time_range`, and each bucket keeps
/// its first sample, its minimum, its maximum and its last sample, in their original order (which
/// draws the same line as the full series at that width). Samples with a non-finite time or value
/// are left out; samples outside `time_range` fall into the first or last bucket. A series of at
/// most `4 * buckets` points is returned whole.
///
/// `time` should be non-decreasing, as a trace's is; otherwise each run of consecutive samples in
/// one bucket is reduced on its own, which still keeps every extreme.
pub fn downsample_min_max(
    time: &[f64],
    values: &[f64],
    time_range: (f64, f64),
    buckets: usize,
) -> Vec<(f64, f64)> {
    let length = time.len().min(values.len());
    let finite = (0..length).filter(|&i| time[i].is_finite() && values[i].is_finite());
    let buckets = buckets.max(1);
    if length <= 4 * buckets {
        return finite.map(|i| (time[i], values[i])).collect();
    }
    let (start, end) = time_range;
    let span = end - start;
    let bucket_of = |t: f64| -> usize {
        if span.is_nan() || span <= 0.0 {
            return 0;
        }
        let position = ((t - start) / span * buckets as f64).floor();
        position.clamp(0.0, (buckets - 1) as f64) as usize
    };
    extreme_rows(finite.map(|i| (i, bucket_of(time[i]))), &[values])
        .into_iter()
        .map(|i| (time[i], values[i]))
        .collect()
}

/// The rule itself: `candidates` are `(row, bucket)` in ascending row order; each run of
/// consecutive candidates in one bucket keeps its first and last row and each channel's rows of
/// minimum and maximum (the first of equal ones; NaN never wins, so a NaN is kept only where a
/// bucket is all NaN).
fn extreme_rows(
    candidates: impl Iterator<Item = (usize, usize)>,
    channels: &[&[f64]],
) -> Vec<usize> {
    let mut kept = Vec::new();
    let mut current: Option<Bucket> = None;
    for (row, index) in candidates {
        match &mut current {
            Some(bucket) if bucket.index == index => bucket.push(row, channels),
            _ => {
                if let Some(bucket) = current.take() {
                    bucket.emit(&mut kept);
                }
                current = Some(Bucket::new(index, row, channels.len()));
            }
        }
    }
    if let Some(bucket) = current {
        bucket.emit(&mut kept);
    }
    kept
}

/// The rows one bucket keeps so far.
struct Bucket {
    index: usize,
    first: usize,
    last: usize,
    /// Per channel, the rows of its minimum and maximum.
    extremes: Vec<(usize, usize)>,
}

impl Bucket {
    fn new(index: usize, row: usize, channels: usize) -> Self {
        Bucket {
            index,
            first: row,
            last: row,
            extremes: vec![(row, row); channels],
        }
    }

    fn push(&mut self, row: usize, channels: &[&[f64]]) {
        self.last = row;
        for (values, (low, high)) in channels.iter().zip(&mut self.extremes) {
            let value = values[row];
            if value < values[*low] || values[*low].is_nan() && !value.is_nan() {
                *low = row;
            }
            if value > values[*high] || values[*high].is_nan() && !value.is_nan() {
                *high = row;
            }
        }
    }

    fn emit(self, out: &mut Vec<usize>) {
        let mut rows = vec![self.first, self.last];
        for (low, high) in self.extremes {
            rows.extend([low, high]);
        }
        rows.sort_unstable();
        rows.dedup();
        out.extend(rows);
    }
}

/// `rows` (ascending) cut to `max_rows` (≥ 2): the first and the last, and evenly spaced ones
/// between. Only for budgets smaller than a single bucket's selection.
fn thin_keeping_ends(rows: Vec<usize>, max_rows: usize) -> Vec<usize> {
    let inner = &rows[1..rows.len() - 1];
    let room = max_rows - 2;
    let mut kept = vec![rows[0]];
    kept.extend((0..room).map(|k| inner[k * inner.len() / room]));
    kept.push(rows[rows.len() - 1]);
    kept
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_short_series_is_kept_whole() {
        let time = [0.0, 1.0, 2.0];
        let values = [3.0, -1.0, 2.0];
        assert_eq!(
            downsample_min_max(&time, &values, (0.0, 2.0), 10),
            vec![(0.0, 3.0), (1.0, -1.0), (2.0, 2.0)]
        );
        assert_eq!(downsample_rows(&[&time, &values], 3), vec![0, 1, 2]);
    }

    #[test]
    fn non_finite_values_are_left_out() {
        let time = [0.0, 1.0, 2.0];
        let values = [1.0, f64::NAN, f64::INFINITY];
        assert_eq!(
            downsample_min_max(&time, &values, (0.0, 2.0), 10),
            vec![(0.0, 1.0)]
        );
    }

    #[test]
    fn rows_keep_every_peak_the_ends_and_the_budget() {
        let t: Vec<f64> = (0..7001).map(|i| i as f64 * 0.01).collect();
        let mut x: Vec<f64> = t.iter().map(|t| t.sin()).collect();
        x[1234] = 50.0;
        x[4321] = -50.0;
        for budget in [5, 100, 500, 1000, 7000] {
            let rows = downsample_rows(&[&t, &x], budget);
            assert!(rows.len() <= budget, "{} rows for {budget}", rows.len());
            assert!(
                rows.len() * 10 >= budget * 8,
                "{} rows for {budget}",
                rows.len()
            );
            assert_eq!((rows[0], *rows.last().unwrap()), (0, 7000));
            assert!(
                rows.windows(2).all(|w| w[0] < w[1]),
                "ascending, no repeats"
            );
            if budget >= 100 {
                assert!(rows.contains(&1234) && rows.contains(&4321), "{budget}");
            }
        }
    }

    #[test]
    fn a_budget_below_one_bucket_still_keeps_both_ends() {
        let t: Vec<f64> = (0..100).map(f64::from).collect();
        let x: Vec<f64> = t.iter().map(|t| (t * 0.37).sin()).collect();
        let y: Vec<f64> = t.iter().map(|t| (t * 0.11).cos()).collect();
        let rows = downsample_rows(&[&t, &x, &y], 3);
        assert_eq!(rows.len(), 3);
        assert_eq!((rows[0], rows[2]), (0, 99));
    }

    #[test]
    fn a_nan_is_kept_only_where_a_bucket_is_all_nan() {
        let t: Vec<f64> = (0..20).map(f64::from).collect();
        let mut x = vec![1.0; 20];
        x[3] = f64::NAN;
        x[7] = 5.0;
        let rows = downsample_rows(&[&x], 6);
        assert!(rows.contains(&7) && !rows.contains(&3), "{rows:?}");
        let _ = t;
    }
}
