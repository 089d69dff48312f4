//! Readable names and units of the AMPC's identified parameters.
//!
//! The controller reports each identified entry of the continuous model ẋ = A·x + B·u + E·w
//! (eq. 17a) as `ident_a_<row>_<column>`, `ident_b_<row>_<input>` or `ident_e_<row>`, with the
//! state names `x y z psi xdot ydot zdot psidot` and the inputs `X Y Z N` (forces in N, the yaw
//! moment in N·m); and the fit's RMS one-step error as `ident_fit_rms`.

/// A symbol and its unit as exponents of (m, s, rad, kg).
type Quantity = (&'static str, [i32; 4]);

/// The symbol and unit of a state.
fn state(name: &str) -> Option<Quantity> {
    Some(match name {
        "x" => ("x", [1, 0, 0, 0]),
        "y" => ("y", [1, 0, 0, 0]),
        "z" => ("z", [1, 0, 0, 0]),
        "psi" => ("ψ", [0, 0, 1, 0]),
        "xdot" => ("ẋ", [1, -1, 0, 0]),
        "ydot" => ("ẏ", [1, -1, 0, 0]),
        "zdot" => ("ż", [1, -1, 0, 0]),
        "psidot" => ("ψ̇", [0, -1, 1, 0]),
        _ => return None,
    })
}

/// (symbol, unit) of an input: forces in N = kg·m/s², the yaw moment in N·m.
fn input(name: &str) -> Option<Quantity> {
    Some(match name {
        "X" | "Y" | "Z" => (
            match name {
                "X" => "X",
                "Y" => "Y",
                _ => "Z",
            },
            [1, -2, 0, 1],
        ),
        "N" => ("N", [2, -2, 0, 1]),
        _ => return None,
    })
}

/// Writes exponents of (m, s, rad, kg) as `m/s²`, `1/kg`, `rad/(kg·m²)`; empty when none.
fn format_unit(exponents: [i32; 4]) -> String {
    const NAMES: [&str; 4] = ["m", "s", "rad", "kg"];
    let power = |name: &str, exponent: i32| match exponent {
        1 => name.to_owned(),
        2 => format!("{name}²"),
        3 => format!("{name}³"),
        e => format!("{name}^{e}"),
    };
    // kg first, then m, rad, s: as units are usually written.
    let order = [3, 0, 2, 1];
    let up: Vec<String> = order
        .iter()
        .filter(|&&i| exponents[i] > 0)
        .map(|&i| power(NAMES[i], exponents[i]))
        .collect();
    let down: Vec<String> = order
        .iter()
        .filter(|&&i| exponents[i] < 0)
        .map(|&i| power(NAMES[i], -exponents[i]))
        .collect();
    let numerator = if up.is_empty() {
        "1".to_owned()
    } else {
        up.join("·")
    };
    match down.len() {
        0 if up.is_empty() => String::new(),
        0 => numerator,
        1 => format!("{numerator}/{}", down[0]),
        _ => format!("{numerator}/({})", down.join("·")),
    }
}

fn quotient(a: [i32; 4], b: [i32; 4]) -> [i32; 4] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2], a[3] - b[3]]
}

/// The readable name and unit of an identified parameter: `ident_a_zdot_zdot` is `A[ż, ż]` in
/// `1/s`, `ident_b_zdot_Z` is `B[ż, Z]` in `1/kg`, `ident_e_zdot` is `E[ż]` in `m/s²`, and
/// `ident_fit_rms` is the fit's RMS one-step error (in the mixed units of the state). `None` for
/// a name that is not one of these.
pub fn identified_parameter_label(name: &str) -> Option<(String, String)> {
    if name == "ident_fit_rms" {
        return Some(("fit RMS one-step error".into(), "state units".into()));
    }
    let derivative =
        |row: &str| state(row).map(|(symbol, unit)| (symbol, quotient(unit, [0, 1, 0, 0])));
    if let Some(rest) = name.strip_prefix("ident_e_") {
        let (row, unit) = derivative(rest)?;
        return Some((format!("E[{row}]"), format_unit(unit)));
    }
    type Lookup = fn(&str) -> Option<Quantity>;
    let (matrix, rest, column): (&str, &str, Lookup) =
        if let Some(rest) = name.strip_prefix("ident_a_") {
            ("A", rest, state)
        } else if let Some(rest) = name.strip_prefix("ident_b_") {
            ("B", rest, input)
        } else {
            return None;
        };
    // The row is a state name, which may itself hold no `_`; the column is the rest.
    let (row, column_name) = rest.split_once('_')?;
    let (row, row_unit) = derivative(row)?;
    let (column, column_unit) = column(column_name)?;
    Some((
        format!("{matrix}[{row}, {column}]"),
        format_unit(quotient(row_unit, column_unit)),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parameters_read_as_matrix_entries_with_their_units() {
        let label = |name| identified_parameter_label(name).unwrap();
        assert_eq!(label("ident_a_zdot_zdot"), ("A[ż, ż]".into(), "1/s".into()));
        assert_eq!(label("ident_a_x_xdot"), ("A[x, ẋ]".into(), String::new()));
        assert_eq!(label("ident_a_zdot_z"), ("A[ż, z]".into(), "1/s²".into()));
        assert_eq!(label("ident_b_zdot_Z"), ("B[ż, Z]".into(), "1/kg".into()));
        assert_eq!(
            label("ident_b_psidot_N"),
            ("B[ψ̇, N]".into(), "rad/(kg·m²)".into())
        );
        assert_eq!(label("ident_e_zdot"), ("E[ż]".into(), "m/s²".into()));
        assert_eq!(label("ident_fit_rms").0, "fit RMS one-step error");
        assert!(identified_parameter_label("ident_rejected").is_none());
        assert!(identified_parameter_label("ident_a_q_x").is_none());
    }
}
