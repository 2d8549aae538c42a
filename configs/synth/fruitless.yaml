# Fruitless orchards for training (issue 16): the training ranges of orchard_yield/synth/ranges.yaml with
# no apple in any scene, so that a model sees young trees, every season's leaf colour, poles and ground
# of the randomised orchards without fruit. The name changes the seeds: tiles differ from `--ranges train`.
#   orchard-yield synth ROOT --random --ranges configs/synth/fruitless.yaml --seed 1700 --tiles 8
extends: train
name: fruitless
fruit:
  p_fruitless_scene: 1.0
