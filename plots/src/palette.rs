//! One colour per run label: 20 distinct colours, then the same again with a dash.

use plotters::style::RGBColor;

/// The Table-1 controllers keep their colour (the first six of [`PALETTE`]) in every figure,
/// whichever subset is drawn.
const CONTROLLERS: [&str; 6] = ["PID", "MF-HOSMC", "MF-HOSMC-AW", "MPC", "AMPC", "open loop"];

/// Twenty colours that stay apart (no two closer than 50 in RGB) on white: the ten of the usual
/// category palette, then ten more. Other labels take the colours no label of the figure holds,
/// in order (those of no controller first); past twenty labels the colours repeat with a dash pattern ([`DASHES`]).
pub const PALETTE: [RGBColor; 20] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
    RGBColor(0, 0, 128),
    RGBColor(128, 0, 0),
    RGBColor(0, 128, 128),
    RGBColor(255, 215, 0),
    RGBColor(102, 204, 0),
    RGBColor(204, 0, 204),
    RGBColor(64, 64, 64),
    RGBColor(250, 128, 114),
    RGBColor(135, 206, 235),
    RGBColor(75, 0, 130),
];

/// (dash, gap) in pixels of the second, third, ... round of the palette.
pub const DASHES: [(u32, u32); 3] = [(8, 4), (3, 3), (12, 4)];

/// Colour of the reference trajectory and of the markers.
pub const REFERENCE: RGBColor = RGBColor(0, 0, 0);
pub const LIMIT: RGBColor = RGBColor(110, 110, 110);
pub const PICKUP: RGBColor = RGBColor(160, 160, 160);

/// How the runs of one label are drawn.
#[derive(Debug, Clone, PartialEq)]
pub struct RunStyle {
    pub label: String,
    pub colour: RGBColor,
    /// `None` for a solid line; (dash, gap) in pixels.
    pub dash: Option<(u32, u32)>,
}

/// The distinct labels of the runs, in order of first appearance, each with its style. Runs with
/// the same label share a style and a legend entry.
pub fn assign(labels: &[&str]) -> Vec<RunStyle> {
    let mut distinct: Vec<&str> = Vec::new();
    for &label in labels {
        if !distinct.contains(&label) {
            distinct.push(label);
        }
    }
    // Slots (round, colour) held: the controllers' own first, then the others' in order.
    let fixed: Vec<Option<usize>> = distinct.iter().map(|label| known_colour(label)).collect();
    let mut taken: Vec<(usize, usize)> =
        fixed.iter().flatten().map(|&colour| (0, colour)).collect();
    // Other labels take the colours of no controller first, so that they are not read as one.
    let order = (CONTROLLERS.len()..PALETTE.len()).chain(0..CONTROLLERS.len());
    let mut free_slots =
        (0..).flat_map(move |round| order.clone().map(move |colour| (round, colour)));
    distinct
        .iter()
        .zip(fixed)
        .map(|(label, fixed)| {
            let (round, colour) = match fixed {
                Some(colour) => (0, colour),
                None => {
                    let slot = free_slots
                        .find(|slot| !taken.contains(slot))
                        .expect("the slots are endless");
                    taken.push(slot);
                    slot
                }
            };
            RunStyle {
                label: (*label).to_owned(),
                colour: PALETTE[colour],
                dash: round
                    .checked_sub(1)
                    .map(|round| DASHES[round % DASHES.len()]),
            }
        })
        .collect()
}

/// The palette index of a Table-1 label, matched ignoring case, `_` for `-` and spaces.
fn known_colour(label: &str) -> Option<usize> {
    let normalise = |text: &str| {
        text.trim()
            .chars()
            .filter(|c| !c.is_whitespace())
            .map(|c| {
                if c == '_' {
                    '-'
                } else {
                    c.to_ascii_uppercase()
                }
            })
            .collect::<String>()
    };
    let label = normalise(label);
    CONTROLLERS
        .iter()
        .position(|known| normalise(known) == label)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_one_labels_keep_their_colour_and_others_get_distinct_ones() {
        let colours = assign(&["mpc", "sweep kp=1", "PID", "sweep kp=2", "mpc"]);
        assert_eq!(colours.len(), 4);
        assert_eq!(colours[0].colour, PALETTE[3]);
        assert_eq!(colours[2].colour, PALETTE[0]);
        assert_ne!(colours[1].colour, colours[3].colour);
        assert_eq!(colours[1].colour, PALETTE[6], "not a controller's colour");
        assert!(colours.iter().all(|style| style.dash.is_none()));
    }

    #[test]
    fn the_palette_colours_stay_apart() {
        for (i, a) in PALETTE.iter().enumerate() {
            for b in &PALETTE[i + 1..] {
                let distance = [(a.0, b.0), (a.1, b.1), (a.2, b.2)]
                    .iter()
                    .map(|&(x, y)| (f64::from(x) - f64::from(y)).powi(2))
                    .sum::<f64>()
                    .sqrt();
                assert!(distance > 50.0, "{a:?} and {b:?} are {distance:.0} apart");
            }
        }
    }

    #[test]
    fn twenty_labels_get_twenty_colours_then_they_repeat_dashed() {
        let names: Vec<String> = (0..45).map(|i| format!("kp={i}")).collect();
        let labels: Vec<&str> = names.iter().map(String::as_str).collect();
        let styles = assign(&labels);
        let solid: Vec<_> = styles[..20].iter().map(|s| s.colour).collect();
        for (i, colour) in solid.iter().enumerate() {
            assert!(!solid[i + 1..].contains(colour), "colour {i} repeats");
        }
        assert!(styles[..20].iter().all(|s| s.dash.is_none()));
        assert_eq!(styles[20].colour, styles[0].colour);
        assert_eq!(styles[20].dash, Some(DASHES[0]));
        assert_eq!(styles[40].dash, Some(DASHES[1]));
        let pairs: Vec<_> = styles.iter().map(|s| (s.colour, s.dash)).collect();
        for (i, pair) in pairs.iter().enumerate() {
            assert!(!pairs[i + 1..].contains(pair), "style {i} repeats");
        }
    }

    #[test]
    fn controllers_and_others_share_the_twenty_colours_without_a_clash() {
        let mut names: Vec<String> = vec!["PID".into(), "AMPC".into()];
        names.extend((0..18).map(|i| format!("run {i}")));
        let labels: Vec<&str> = names.iter().map(String::as_str).collect();
        let styles = assign(&labels);
        let colours: Vec<_> = styles.iter().map(|s| s.colour).collect();
        for (i, colour) in colours.iter().enumerate() {
            assert!(!colours[i + 1..].contains(colour), "colour {i} repeats");
        }
        assert!(styles.iter().all(|s| s.dash.is_none()));
    }
}
