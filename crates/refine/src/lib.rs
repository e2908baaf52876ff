//! The learned refiner of TerraMesh (paper Sec. V-B): ResNet-18 features of RGB + rendered initial depth +
//! distance transform, sampled at the projected grid vertices, three stages of graph convolution that
//! predict vertex offsets, and the training loop. This is the only library crate that links libtorch.

pub use tch;

#[cfg(test)]
mod tests {
    use tch::{Kind, Tensor};

    /// libtorch links and runs: a tensor op and a backward pass on CPU with a known gradient.
    #[test]
    fn libtorch_forward_and_backward_on_cpu() {
        let x = Tensor::from_slice(&[1.0f32, 2.0, 3.0]).set_requires_grad(true);
        let y = (&x * &x).sum(Kind::Float); // y = sum x², dy/dx = 2x
        assert_eq!(y.double_value(&[]), 14.0);
        y.backward();
        let g: Vec<f32> = Vec::try_from(x.grad()).unwrap();
        assert_eq!(g, vec![2.0, 4.0, 6.0]);
    }
}
