"""The detector's input transform without torchvision's resizing (stages/segmentation/model.py).

Its own module because torchvision is imported only where a Mask R-CNN is built: importing it
pulls in torch._dynamo, 1.4-1.6 s of every `dlpose` command's start on a 2-core CPU."""

from __future__ import annotations

from torchvision.models.detection.transform import GeneralizedRCNNTransform


class FixedScale(GeneralizedRCNNTransform):
    """torchvision's detection transform (normalization, batching) without its resizing, in
    training and inference alike. torchvision skips it only in training (`_skip_resize`); in
    inference it would enlarge a frame reduced below input_size back to it, and shrink a frame
    enlarged past it: the larva would come back to the size the caller took it from."""

    def __init__(self, transform: GeneralizedRCNNTransform):
        super().__init__(
            transform.min_size, transform.max_size, transform.image_mean, transform.image_std
        )

    def resize(self, image, target=None):
        return image, target
