//! Small vector helpers on `[f64; 3]` for the hot loops.
//!
//! The DEM kernels work on plain arrays so that the particle records keep a fixed, padded layout
//! (see [`crate::physics::dem::particles`]); nalgebra types are used where the algebra is richer
//! (clumps, inertia tensors, quaternions). Every function here is `#[inline(always)]` and
//! branch-free.

/// A 3-vector in SI units; the meaning (m, m/s, N, ...) is given by the field that holds it.
pub type V3 = [f64; 3];

/// The zero vector.
pub const ZERO: V3 = [0.0; 3];

#[inline(always)]
pub fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

#[inline(always)]
pub fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline(always)]
pub fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// `a + b * s`.
#[inline(always)]
pub fn axpy(a: V3, b: V3, s: f64) -> V3 {
    [a[0] + b[0] * s, a[1] + b[1] * s, a[2] + b[2] * s]
}

#[inline(always)]
pub fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline(always)]
pub fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline(always)]
pub fn norm2(a: V3) -> f64 {
    dot(a, a)
}

#[inline(always)]
pub fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}

/// Converts to nalgebra for the non-hot code.
#[inline]
pub fn to_na(a: V3) -> nalgebra::Vector3<f64> {
    nalgebra::Vector3::new(a[0], a[1], a[2])
}

/// Converts from nalgebra.
#[inline]
pub fn from_na(v: &nalgebra::Vector3<f64>) -> V3 {
    [v.x, v.y, v.z]
}
