//! Small linear-algebra helpers shared by the model.

use nalgebra::{Matrix3, Vector3};

/// Skew-symmetric cross-product matrix: `skew(a) * b == a.cross(&b)`.
pub fn skew(a: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -a[2], a[1], a[2], 0.0, -a[0], -a[1], a[0], 0.0)
}

/// Wrap an angle to (−π, π].
pub fn wrap_angle(angle: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    // Within one turn the remainder of rem_euclid is the angle itself (fmod is exact), so skip
    // the costly fmod; the result is the same bits.
    let mut a = if angle.abs() < TAU {
        if angle < 0.0 { angle + TAU } else { angle }
    } else {
        angle.rem_euclid(TAU)
    };
    if a > PI {
        a -= 2.0 * PI;
    }
    a
}

/// [`wrap_angle`] that returns an angle already in (−π, π] unchanged, bit for bit (`wrap_angle`
/// rounds a negative one through +2π), and skips the remainder for it: the estimator's innovations
/// and the sensors' angles, which are almost always in range.
pub fn wrap_angle_in_range(angle: f64) -> f64 {
    use std::f64::consts::PI;
    if -PI < angle && angle <= PI {
        angle
    } else {
        wrap_angle(angle)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrapping_in_range_keeps_in_range_angles_and_otherwise_wraps() {
        use std::f64::consts::PI;
        for a in [0.0, -1e-20, 1.0, -3.0, PI] {
            assert_eq!(wrap_angle_in_range(a).to_bits(), a.to_bits());
        }
        for a in [-PI, 4.0, -7.5, 100.0] {
            assert_eq!(wrap_angle_in_range(a).to_bits(), wrap_angle(a).to_bits());
        }
    }

    #[test]
    fn skew_matrix_is_the_cross_product() {
        let a = Vector3::new(1.0, -2.0, 0.5);
        let b = Vector3::new(0.3, 4.0, -1.0);
        assert!((skew(&a) * b - a.cross(&b)).norm() < 1e-12);
        assert!((skew(&a) + skew(&a).transpose()).norm() == 0.0);
    }

    #[test]
    fn wrapped_angles_lie_in_the_half_open_interval() {
        use std::f64::consts::PI;
        assert!((wrap_angle(PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-12);
        assert!((wrap_angle(0.25)).abs() - 0.25 < 1e-12);
    }
}
