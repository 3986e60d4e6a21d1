# For tests: 2 short episodes per class at a small resolution.
name: tiny
episodes_per_class: 2
image_width: 320
image_height: 180
move_s: [2.0, 3.0]
