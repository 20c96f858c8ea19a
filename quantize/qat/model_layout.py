"""Which convs the QAT model has and what their tensors are called (from the deployable form's layout)."""

from ...models.deployable import BACKBONE, HEADS, POOL_AFTER

__all__ = ["BACKBONE", "HEADS", "POOL_AFTER", "LAST_CONVS", "UNITS", "ALL_CONVS", "HEAD_OUTPUT"]

LAST_CONVS = (HEADS[0][1], HEADS[1][1])  # convPb (semi), convDb (desc)
UNITS = BACKBONE + (HEADS[0][0], HEADS[1][0])  # conv -> ReLU [-> affine]
ALL_CONVS = UNITS + LAST_CONVS
HEAD_OUTPUT = {"convPb": "semi", "convDb": "desc"}
