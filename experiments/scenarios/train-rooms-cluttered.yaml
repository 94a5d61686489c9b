# train-rooms' walls and doorways with five discs instead of two, redrawn at every respawn: discs
# land beside walls and doorways too (their placement keeps clear of each other, not of interior
# walls), so passages of about a metre between a disc and a wall are seen in training. Used by
#   python -m experiments.reproduce only=[otd3-path-clutter]
name: train-rooms-cluttered
arena: [8.0, 8.0]
segments: [[0.0, 3.0, 5.0, 3.0], [6.2, 3.0, 8.0, 3.0], [3.4, 3.0, 3.4, 5.6], [3.4, 6.8, 3.4, 8.0]]
discs: [[1.5, 1.5, 0.3], [6.5, 5.5, 0.3], [4.5, 1.5, 0.3], [1.5, 5.0, 0.3], [6.5, 1.5, 0.3]]
randomize: true
pedestrians:
  count: 3
