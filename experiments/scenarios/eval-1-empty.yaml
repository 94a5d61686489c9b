# eval-1's walls, doorways and discs without its two pedestrians: the static map alone, e.g. for
#   python -m experiments.evaluate run_dir=pretrained/otd3-path-mid scenario=experiments/scenarios/eval-1-empty.yaml policy=hint
name: eval-1-empty
arena: [8.0, 8.0]
segments: [[2.7, 0.0, 2.7, 3.0], [2.7, 4.2, 2.7, 8.0], [5.3, 0.0, 5.3, 4.8], [5.3, 6.0, 5.3, 8.0]]
discs: [[1.3, 2.0, 0.3], [4.0, 6.5, 0.3], [4.0, 1.5, 0.3], [6.7, 4.0, 0.3]]
pedestrians:
  count: 0
