//! Seeded noise: Perlin gradient noise for the solid wall texture, and stateless hashes for
//! per-pixel sensor noise (so parallel rendering stays deterministic).

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Improved Perlin noise (Perlin 2002) over a seeded permutation table. Values in about [-1, 1].
#[derive(Debug, Clone)]
pub struct Perlin {
    perm: Box<[u8; 512]>,
}

#[inline]
fn fade(t: f32) -> f32 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// `floor` without a libm call (the default x86-64 target has no SSE4.1 `roundps`).
#[inline]
fn fast_floor(x: f32) -> f32 {
    let i = x as i32 as f32;
    if x < i {
        i - 1.0
    } else {
        i
    }
}

#[inline]
fn lerp(t: f32, a: f32, b: f32) -> f32 {
    a + t * (b - a)
}

/// Perlin's 12 cube-edge gradients, padded to 16 so a 4-bit hash picks one without branches.
const GRADS: [[f32; 3]; 16] = [
    [1.0, 1.0, 0.0],
    [-1.0, 1.0, 0.0],
    [1.0, -1.0, 0.0],
    [-1.0, -1.0, 0.0],
    [1.0, 0.0, 1.0],
    [-1.0, 0.0, 1.0],
    [1.0, 0.0, -1.0],
    [-1.0, 0.0, -1.0],
    [0.0, 1.0, 1.0],
    [0.0, -1.0, 1.0],
    [0.0, 1.0, -1.0],
    [0.0, -1.0, -1.0],
    [1.0, 1.0, 0.0],
    [0.0, -1.0, 1.0],
    [-1.0, 1.0, 0.0],
    [0.0, -1.0, -1.0],
];

#[inline]
fn grad(hash: u8, x: f32, y: f32, z: f32) -> f32 {
    let g = GRADS[(hash & 15) as usize];
    g[0] * x + g[1] * y + g[2] * z
}

impl Perlin {
    pub fn new(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut p: Vec<u8> = (0..=255u8).collect();
        p.shuffle(&mut rng);
        let mut perm = Box::new([0u8; 512]);
        for (i, v) in perm.iter_mut().enumerate() {
            *v = p[i & 255];
        }
        Perlin { perm }
    }

    #[inline]
    pub fn noise(&self, x: f32, y: f32, z: f32) -> f32 {
        let (xf, yf, zf) = (fast_floor(x), fast_floor(y), fast_floor(z));
        let xi = (xf as i32 & 255) as usize;
        let yi = (yf as i32 & 255) as usize;
        let zi = (zf as i32 & 255) as usize;
        let (x, y, z) = (x - xf, y - yf, z - zf);
        let (u, v, w) = (fade(x), fade(y), fade(z));
        let p = &*self.perm;
        // Every index stays below 512 (255 + 255 + 1), masked so no bounds checks remain.
        let a = (p[xi] as usize + yi) & 511;
        let aa = (p[a] as usize + zi) & 511;
        let ab = (p[(a + 1) & 511] as usize + zi) & 511;
        let b = (p[(xi + 1) & 511] as usize + yi) & 511;
        let ba = (p[b] as usize + zi) & 511;
        let bb = (p[(b + 1) & 511] as usize + zi) & 511;
        let (aa1, ab1, ba1, bb1) = (
            (aa + 1) & 511,
            (ab + 1) & 511,
            (ba + 1) & 511,
            (bb + 1) & 511,
        );
        lerp(
            w,
            lerp(
                v,
                lerp(u, grad(p[aa], x, y, z), grad(p[ba], x - 1.0, y, z)),
                lerp(
                    u,
                    grad(p[ab], x, y - 1.0, z),
                    grad(p[bb], x - 1.0, y - 1.0, z),
                ),
            ),
            lerp(
                v,
                lerp(
                    u,
                    grad(p[aa1], x, y, z - 1.0),
                    grad(p[ba1], x - 1.0, y, z - 1.0),
                ),
                lerp(
                    u,
                    grad(p[ab1], x, y - 1.0, z - 1.0),
                    grad(p[bb1], x - 1.0, y - 1.0, z - 1.0),
                ),
            ),
        )
    }

    /// Perlin noise with lattice period `period` (a power of two <= 256) on every axis.
    pub fn periodic(&self, q: [f32; 3], period: usize) -> f32 {
        let m = period - 1;
        let fl = q.map(fast_floor);
        let i = fl.map(|f| f as i32 as usize);
        let f = [q[0] - fl[0], q[1] - fl[1], q[2] - fl[2]];
        let p = &*self.perm;
        let hash = |dx: usize, dy: usize, dz: usize| {
            let x = (i[0] + dx) & m;
            let y = (i[1] + dy) & m;
            let z = (i[2] + dz) & m;
            p[(p[(p[x] as usize + y) & 511] as usize + z) & 511]
        };
        let (u, v, w) = (fade(f[0]), fade(f[1]), fade(f[2]));
        let g = |dx: usize, dy: usize, dz: usize| {
            grad(
                hash(dx, dy, dz),
                f[0] - dx as f32,
                f[1] - dy as f32,
                f[2] - dz as f32,
            )
        };
        lerp(
            w,
            lerp(
                v,
                lerp(u, g(0, 0, 0), g(1, 0, 0)),
                lerp(u, g(0, 1, 0), g(1, 1, 0)),
            ),
            lerp(
                v,
                lerp(u, g(0, 0, 1), g(1, 0, 1)),
                lerp(u, g(0, 1, 1), g(1, 1, 1)),
            ),
        )
    }

    #[inline]
    pub fn noise3(&self, p: [f32; 3]) -> f32 {
        self.noise(p[0], p[1], p[2])
    }
}

/// Samples per lattice unit and size of a [`NoiseTile`] (its period is 64 / 4 = 16 units).
const TILE_SPU: f32 = 4.0;
const TILE: usize = 64;

/// Perlin noise tabulated on a periodic grid and looked up trilinearly: about three times
/// cheaper than evaluating it, and one tile (1 MiB) stays in cache. The lookup is continuous;
/// its slope changes at 1/4 lattice unit, which the texture does not show.
#[derive(Debug, Clone)]
pub struct NoiseTile {
    data: Vec<f32>,
}

impl NoiseTile {
    pub fn new(seed: u64) -> Self {
        let perlin = Perlin::new(seed);
        let period = (TILE as f32 / TILE_SPU) as usize;
        let mut data = vec![0f32; TILE * TILE * TILE];
        for z in 0..TILE {
            for y in 0..TILE {
                for x in 0..TILE {
                    let q = [x, y, z].map(|c| c as f32 / TILE_SPU);
                    data[(z * TILE + y) * TILE + x] = perlin.periodic(q, period);
                }
            }
        }
        NoiseTile { data }
    }

    #[inline]
    pub fn noise(&self, x: f32, y: f32, z: f32) -> f32 {
        let (u, v, w) = (x * TILE_SPU, y * TILE_SPU, z * TILE_SPU);
        let (fu, fv, fw) = (fast_floor(u), fast_floor(v), fast_floor(w));
        let (tx, ty, tz) = (u - fu, v - fv, w - fw);
        let m = TILE - 1;
        let (x0, y0, z0) = (
            fu as i32 as usize & m,
            fv as i32 as usize & m,
            fw as i32 as usize & m,
        );
        let (x1, y1, z1) = ((x0 + 1) & m, (y0 + 1) & m, (z0 + 1) & m);
        let at = |x: usize, y: usize, z: usize| {
            self.data[((z * TILE + y) * TILE + x) & (TILE * TILE * TILE - 1)]
        };
        let c00 = lerp(tx, at(x0, y0, z0), at(x1, y0, z0));
        let c10 = lerp(tx, at(x0, y1, z0), at(x1, y1, z0));
        let c01 = lerp(tx, at(x0, y0, z1), at(x1, y0, z1));
        let c11 = lerp(tx, at(x0, y1, z1), at(x1, y1, z1));
        lerp(tz, lerp(ty, c00, c10), lerp(ty, c01, c11))
    }
}

/// SplitMix64 finaliser: a good 64-bit mix for stateless hashing.
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[inline]
pub fn hash3(a: u64, b: u64, c: u64) -> u64 {
    mix64(mix64(mix64(a) ^ b) ^ c)
}

/// Uniform in [0, 1) from a hash.
#[inline]
pub fn unit(h: u64) -> f32 {
    (h >> 40) as f32 / (1u64 << 24) as f32
}

/// Approximately standard normal from a hash (sum of four uniforms, rescaled).
#[inline]
pub fn gauss(h: u64) -> f32 {
    let s =
        ((h & 0xFFFF) + ((h >> 16) & 0xFFFF) + ((h >> 32) & 0xFFFF) + (h >> 48)) as f32 / 65536.0;
    // Sum of 4 U(0,1): mean 2, variance 1/3.
    (s - 2.0) * 1.732_050_8
}

/// Band-limited noise: a sum of a few sinusoids with seeded frequencies in `[f_lo, f_hi]` Hz
/// and phases. Smooth, continuous in time, roughly unit RMS.
#[derive(Debug, Clone)]
pub struct BandNoise {
    terms: Vec<(f64, f64, f64)>,
}

impl BandNoise {
    pub fn new(rng: &mut impl rand::Rng, f_lo: f64, f_hi: f64, n: usize) -> Self {
        let amp = (2.0 / n as f64).sqrt();
        let terms = (0..n)
            .map(|_| {
                let f = rng.gen_range(f_lo..=f_hi);
                let phase = rng.gen_range(0.0..std::f64::consts::TAU);
                (f, phase, amp * rng.gen_range(0.6..1.4))
            })
            .collect();
        BandNoise { terms }
    }

    pub fn at(&self, t: f64) -> f64 {
        self.terms
            .iter()
            .map(|(f, ph, a)| a * (std::f64::consts::TAU * f * t + ph).sin())
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perlin_is_seeded_and_bounded() {
        let a = Perlin::new(1);
        let b = Perlin::new(1);
        let c = Perlin::new(2);
        let mut differs = false;
        for i in 0..1000 {
            let x = i as f32 * 0.137;
            let v = a.noise(x, x * 0.7, -x * 0.3);
            assert_eq!(v, b.noise(x, x * 0.7, -x * 0.3));
            assert!(v.abs() <= 1.1, "{v}");
            differs |= v != c.noise(x, x * 0.7, -x * 0.3);
        }
        assert!(differs);
    }

    #[test]
    fn gauss_has_unit_variance() {
        let n = 20000;
        let xs: Vec<f32> = (0..n).map(|i| gauss(mix64(i))).collect();
        let mean = xs.iter().sum::<f32>() / n as f32;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / n as f32;
        assert!(
            mean.abs() < 0.05 && (var - 1.0).abs() < 0.05,
            "{mean} {var}"
        );
    }
}
