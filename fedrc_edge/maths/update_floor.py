"""The default floor of the update screen's and the clip bound's yardstick (pure; no
numpy, so that the command line's help imports it for free).

The yardstick of a group of tensors is the lower median of the children's update norms,
never below a floor: ``min_update_scale`` times the norm of what the children started from
in that group, so that children sending (nearly) nothing cannot make an honest one the
outlier. The floor must never lift the yardstick above the honest children's own scale,
or an update a little over ``max_update_ratio`` times an honest one passes beside it
(issue 47: 1% of |base| let a reversed update at 10.1x, and up to 25x, pass beside one
honest edge that had trained one step).

Measured (docs/results/update-norms.md): on CamVid with the experiments' local training
(one epoch, batch 8, Adam at 1e-3) every honest edge's update was at least 0.0196 of
|base| in its group over 40 rounds and every configuration run; one Adam step at the
default learning rate moves each weight by lr, 0.004 of |base| for deeplabv3plus-tiny.
The default stays a factor 4 under the smaller of the two.
"""

DEFAULT_MIN_UPDATE_SCALE = 0.001
