//! The Gaussian model on the CPU side: parameters in gsplat's conventions.

pub mod ply;

/// Rotation matrix (row-major) of the quaternion (w, x, y, z) after normalisation, in f64
/// (CPU reference renderer, COLMAP poses).
pub fn quat_to_rotmat(q: [f64; 4]) -> [[f64; 3]; 3] {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let [w, x, y, z] = q.map(|v| v / n);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// The highest SH degree that splats may store.
pub const MAX_SH_DEGREE: u32 = 3;

/// Number of SH coefficients per colour channel for degree `d`.
pub fn sh_coeffs(degree: u32) -> usize {
    ((degree + 1) * (degree + 1)) as usize
}

/// Gaussian parameters, flat row-major arrays (gsplat names and conventions):
/// - `means` \[N,3\] world positions
/// - `log_scales` \[N,3\] (the renderer uses exp)
/// - `quats` \[N,4\] (w,x,y,z), unnormalised (the renderer normalises)
/// - `opacities` \[N\] logits (the renderer uses sigmoid)
/// - `sh` \[N,K,3\], K = (sh_degree+1)², standard real SH basis, coefficient-major per Gaussian
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Splats {
    pub means: Vec<f32>,
    pub log_scales: Vec<f32>,
    pub quats: Vec<f32>,
    pub opacities: Vec<f32>,
    pub sh: Vec<f32>,
    pub sh_degree: u32,
}

impl Splats {
    pub fn len(&self) -> usize {
        self.opacities.len()
    }

    pub fn is_empty(&self) -> bool {
        self.opacities.is_empty()
    }

    pub fn coeffs_per_channel(&self) -> usize {
        sh_coeffs(self.sh_degree)
    }

    /// Checks that every array has the length N implies.
    pub fn validate(&self) -> anyhow::Result<()> {
        let n = self.len();
        let k = self.coeffs_per_channel();
        let checks = [
            ("means", self.means.len(), 3 * n),
            ("log_scales", self.log_scales.len(), 3 * n),
            ("quats", self.quats.len(), 4 * n),
            ("sh", self.sh.len(), 3 * k * n),
        ];
        for (name, got, want) in checks {
            anyhow::ensure!(
                got == want,
                "splats: {name} has {got} values, expected {want} for N={n}"
            );
        }
        anyhow::ensure!(
            self.sh_degree <= MAX_SH_DEGREE,
            "splats: SH degree {} > {MAX_SH_DEGREE}",
            self.sh_degree
        );
        Ok(())
    }
}
