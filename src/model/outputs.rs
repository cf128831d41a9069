//! The vision network's tensor interface: input and output names, the per-image outputs,
//! and checking and splitting a batch's outputs into them. A new output is named here,
//! declared in the bundle's manifest, checked against that declaration at load
//! (`model::load`) and taken from the session by name (`session::VisionSession::run_batch`).

use crate::error::{Result, SeaError};

/// The input tensor: `[batch, 3, H, W]` float32.
pub const IMAGE: &str = "image";
/// `[batch, actions]` logits of the action head.
pub const ACTION_LOGITS: &str = "action_logits";
/// `[batch, objects]` logits of the object head.
pub const OBJECT_LOGITS: &str = "object_logits";
/// `[batch, patches, dim]` CLIP-space patch embeddings (the heatmaps' source).
pub const PATCH_EMBEDS: &str = "patch_embeds";

/// Every output the server reads, in the order [`ImageOutput`] holds them.
pub const OUTPUTS: [&str; 3] = [ACTION_LOGITS, OBJECT_LOGITS, PATCH_EMBEDS];

/// The network's outputs for one image.
#[derive(Debug, Clone)]
pub struct ImageOutput {
    pub action_logits: Vec<f32>,
    pub object_logits: Vec<f32>,
    /// `patches × dim`, row-major.
    pub patch_embeds: Vec<f32>,
}

/// Floats per image of each output, as the manifest declares them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OutputSizes {
    pub actions: usize,
    pub objects: usize,
    pub patches: usize,
    pub dim: usize,
}

/// The outputs of one batch, each tensor row-major over the batch.
#[derive(Debug)]
pub struct BatchOutput {
    pub batch: usize,
    /// In the order of [`OUTPUTS`].
    pub tensors: [Vec<f32>; 3],
}

impl BatchOutput {
    /// Checks each tensor holds `batch` rows of the declared size.
    pub fn check(&self, sizes: OutputSizes) -> Result<()> {
        let want = [sizes.actions, sizes.objects, sizes.patches * sizes.dim];
        for ((name, t), per_image) in OUTPUTS.iter().zip(&self.tensors).zip(want) {
            if t.len() != per_image * self.batch {
                return Err(SeaError::Bundle(format!(
                    "{name} has {} values for {} images, expected {per_image} per image",
                    t.len(),
                    self.batch
                )));
            }
        }
        Ok(())
    }

    /// One [`ImageOutput`] per image, in batch order.
    pub fn split(self) -> Vec<ImageOutput> {
        let n = self.batch.max(1);
        let [a, o, p] = &self.tensors;
        let rows = |t: &Vec<f32>| t.chunks_exact(t.len() / n).map(<[f32]>::to_vec).collect();
        let (a, o, p): (Vec<_>, Vec<_>, Vec<_>) = (rows(a), rows(o), rows(p));
        a.into_iter()
            .zip(o)
            .zip(p)
            .map(
                |((action_logits, object_logits), patch_embeds)| ImageOutput {
                    action_logits,
                    object_logits,
                    patch_embeds,
                },
            )
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_batch_splits_into_rows_in_order() {
        let out = BatchOutput {
            batch: 2,
            tensors: [
                vec![1., 2., 3., 4.],
                vec![5., 6.],
                vec![7., 8., 9., 10., 11., 12.],
            ],
        };
        let sizes = OutputSizes {
            actions: 2,
            objects: 1,
            patches: 3,
            dim: 1,
        };
        out.check(sizes).unwrap();
        let rows = out.split();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[1].action_logits, [3., 4.]);
        assert_eq!(rows[1].object_logits, [6.]);
        assert_eq!(rows[0].patch_embeds, [7., 8., 9.]);
    }

    #[test]
    fn wrong_sizes_name_the_output() {
        let out = BatchOutput {
            batch: 1,
            tensors: [vec![1.], vec![1.], vec![1.]],
        };
        let sizes = OutputSizes {
            actions: 1,
            objects: 1,
            patches: 2,
            dim: 1,
        };
        let e = out.check(sizes).unwrap_err().to_string();
        assert!(e.contains("patch_embeds"), "{e}");
    }
}
