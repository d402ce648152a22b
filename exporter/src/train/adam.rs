//! Adam (Kingma & Ba), as `torch.optim.Adam` with the paper's settings (lr 1e-3, betas
//! (0.9, 0.999), eps 1e-8, no weight decay). Written here rather than taken from candle-nn because
//! candle's AdamW keeps its moments private (a checkpoint must hold them) and decays weights by
//! 0.01 by default.

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};

pub const BETA1: f64 = 0.9;
pub const BETA2: f64 = 0.999;
pub const EPS: f64 = 1e-8;

pub struct Adam {
    pub lr: f64,
    /// Steps taken (for the bias corrections).
    pub t: u64,
    pub params: Vec<(String, Var)>,
    /// First and second moments, one per parameter.
    pub m: Vec<Tensor>,
    pub v: Vec<Tensor>,
}

impl Adam {
    pub fn new(params: Vec<(String, Var)>, lr: f64) -> Result<Adam> {
        let m = params
            .iter()
            .map(|(_, p)| p.zeros_like())
            .collect::<Result<Vec<_>>>()?;
        let v = m.clone();
        Ok(Adam {
            lr,
            t: 0,
            params,
            m,
            v,
        })
    }

    /// One update; parameters without a gradient are left alone (as torch does for `None`).
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.t += 1;
        let c1 = 1.0 - BETA1.powi(self.t as i32);
        let c2 = 1.0 - BETA2.powi(self.t as i32);
        for (i, (_, p)) in self.params.iter().enumerate() {
            let Some(g) = grads.get(p.as_tensor()) else {
                continue;
            };
            // Gradients computed from parameters carry the op graph that made them: without
            // the detach, the moments would keep every step's graph alive.
            let g = g.detach();
            let m = ((&self.m[i] * BETA1)? + (&g * (1.0 - BETA1))?)?;
            let v = ((&self.v[i] * BETA2)? + (g.sqr()? * (1.0 - BETA2))?)?;
            let denom = ((&v / c2)?.sqrt()? + EPS)?;
            let upd = ((&m / c1)? / denom)?;
            p.set(&(p.as_tensor() - (upd * self.lr)?)?)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Adam's first step moves every coordinate by lr·sign(g) (bias-corrected m/√v = g/|g|).
    #[test]
    fn first_step_is_lr_times_sign() {
        let dev = Device::Cpu;
        let p = Var::from_tensor(&Tensor::new(&[1.0f32, -2.0, 3.0], &dev).unwrap()).unwrap();
        let loss = (p.as_tensor() * Tensor::new(&[2.0f32, -0.5, 0.0], &dev).unwrap())
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        let mut opt = Adam::new(vec![("p".into(), p.clone())], 0.1).unwrap();
        opt.step(&grads).unwrap();
        let v = p.as_tensor().to_vec1::<f32>().unwrap();
        assert!((v[0] - 0.9).abs() < 1e-6 && (v[1] + 1.9).abs() < 1e-6);
        assert!(
            (v[2] - 3.0).abs() < 1e-6,
            "zero gradient, no move: {}",
            v[2]
        );
    }
}
