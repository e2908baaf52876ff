//! Adam with AMSGrad (Reddi et al. 2018), as torch.optim.Adam(amsgrad=True) computes it, with its
//! state exposed as named tensors so that a killed training run resumes exactly. (tch's own optimizer
//! keeps its moments inside libtorch where they cannot be saved.)

use std::collections::BTreeMap;

use tch::nn::VarStore;
use tch::Tensor;

use crate::{RefineError, Result};

/// The optimizer over every trainable variable of a [`VarStore`].
#[derive(Debug)]
pub struct Adam {
    /// Learning rate.
    pub lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    step: i64,
    params: Vec<(String, Tensor)>,
    exp_avg: Vec<Tensor>,
    exp_avg_sq: Vec<Tensor>,
    max_exp_avg_sq: Vec<Tensor>,
}

impl Adam {
    /// AMSGrad Adam at `lr` with torch's defaults (betas 0.9, 0.999; eps 1e-8; no weight decay).
    pub fn new(vs: &VarStore, lr: f64) -> Self {
        let sorted: BTreeMap<String, Tensor> = vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
        let params: Vec<(String, Tensor)> = sorted.into_iter().collect();
        let zeros = || params.iter().map(|(_, p)| p.zeros_like().detach()).collect::<Vec<_>>();
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 0,
            exp_avg: zeros(),
            exp_avg_sq: zeros(),
            max_exp_avg_sq: zeros(),
            params,
        }
    }

    /// Steps taken.
    pub fn steps(&self) -> i64 {
        self.step
    }

    /// Clears every parameter's gradient.
    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            p.zero_grad();
        }
    }

    /// One update from the gradients autograd left on the parameters (a parameter without a
    /// gradient is treated as having gradient 0).
    pub fn step(&mut self) {
        let _guard = tch::no_grad_guard();
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2 = 1.0 - self.beta2.powi(self.step as i32);
        for i in 0..self.params.len() {
            let p = &mut self.params[i].1;
            let g = p.grad();
            let g = if g.defined() { g } else { p.zeros_like() };
            let m = &mut self.exp_avg[i];
            *m = &*m * self.beta1 + &g * (1.0 - self.beta1);
            let v = &mut self.exp_avg_sq[i];
            *v = &*v * self.beta2 + &g * &g * (1.0 - self.beta2);
            let vmax = &mut self.max_exp_avg_sq[i];
            *vmax = vmax.maximum(v);
            let denom = vmax.sqrt() / bc2.sqrt() + self.eps;
            let update = &self.exp_avg[i] / denom * (self.lr / bc1);
            let _ = p.f_sub_(&update);
        }
    }

    /// The state as named CPU tensors (`adam.step`, `adam.m.NAME`, `adam.v.NAME`, `adam.vmax.NAME`).
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = vec![("adam.step".to_string(), Tensor::from_slice(&[self.step]))];
        for (i, (name, _)) in self.params.iter().enumerate() {
            for (key, t) in [("m", &self.exp_avg[i]), ("v", &self.exp_avg_sq[i]), ("vmax", &self.max_exp_avg_sq[i])] {
                out.push((format!("adam.{key}.{name}"), t.to_device(tch::Device::Cpu)));
            }
        }
        out
    }

    /// Restores [`Adam::state`] (taking its tensors out of `state`).
    pub fn load_state(&mut self, state: &mut BTreeMap<String, Tensor>) -> Result<()> {
        let missing = |k: &str| RefineError::BadInput(format!("optimizer state lacks `{k}`"));
        self.step = state.remove("adam.step").ok_or_else(|| missing("adam.step"))?.int64_value(&[0]);
        let device = self.params.first().map(|(_, p)| p.device()).unwrap_or(tch::Device::Cpu);
        for (i, (name, p)) in self.params.iter().enumerate() {
            for (key, slot) in
                [("m", &mut self.exp_avg[i]), ("v", &mut self.exp_avg_sq[i]), ("vmax", &mut self.max_exp_avg_sq[i])]
            {
                let k = format!("adam.{key}.{name}");
                let t = state.remove(&k).ok_or_else(|| missing(&k))?;
                if t.size() != p.size() {
                    return Err(RefineError::BadInput(format!("optimizer state `{k}` has shape {:?}", t.size())));
                }
                *slot = t.to_kind(p.kind()).to_device(device);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::{self, Module};
    use tch::{Device, Kind};

    /// Two steps on f(w) = sum (w - 3)^2 from w = 0 match the AMSGrad formulas worked by hand.
    #[test]
    fn matches_hand_computed_amsgrad_steps() {
        let vs = VarStore::new(Device::Cpu);
        let w = vs.root().zeros("w", &[2]);
        let mut adam = Adam::new(&vs, 0.1);
        let mut expected = [0.0f64; 2];
        let (mut m, mut v, mut vmax) = (0.0, 0.0, 0.0f64);
        for t in 1..=2 {
            adam.zero_grad();
            let loss = (&w - 3.0).square().sum(Kind::Float);
            loss.backward();
            adam.step();
            // By hand, both coordinates alike.
            let g = 2.0 * (expected[0] - 3.0);
            m = 0.9 * m + 0.1 * g;
            v = 0.999 * v + 0.001 * g * g;
            vmax = vmax.max(v);
            let step = 0.1 / (1.0 - 0.9f64.powi(t)) * m / ((vmax / (1.0 - 0.999f64.powi(t))).sqrt() + 1e-8);
            expected = [expected[0] - step, expected[1] - step];
        }
        let got: Vec<f32> = Vec::try_from(&w).unwrap();
        assert!((got[0] as f64 - expected[0]).abs() < 1e-6, "{got:?} vs {expected:?}");
        assert!((expected[0] - 0.2).abs() < 1e-3, "two steps of 0.1 each: {expected:?}");
    }

    /// Saving the state and loading it into a fresh optimizer continues identically.
    #[test]
    fn state_round_trip_continues_identically() {
        let run = |resume: bool| -> Vec<f32> {
            tch::manual_seed(3);
            let vs = VarStore::new(Device::Cpu);
            let lin = nn::linear(vs.root() / "lin", 3, 1, Default::default());
            let x = Tensor::from_slice(&[1f32, -2.0, 0.5]).view([1, 3]);
            let mut adam = Adam::new(&vs, 0.05);
            for i in 0..4 {
                if resume && i == 2 {
                    let mut state: BTreeMap<String, Tensor> = adam.state().into_iter().collect();
                    adam = Adam::new(&vs, 0.05);
                    adam.load_state(&mut state).unwrap();
                    assert!(state.is_empty());
                }
                adam.zero_grad();
                lin.forward(&x).square().sum(Kind::Float).backward();
                adam.step();
            }
            Vec::try_from(lin.ws.view([-1])).unwrap()
        };
        assert_eq!(run(false), run(true));
    }
}
