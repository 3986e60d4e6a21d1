# Like the NICOL recordings: 1920x1080 fish-eye, 10-20 s held per lift, ~57k images in all.
name: paper
episodes_per_class: 15
image_width: 1920
image_height: 1080
move_s: [8.0, 16.0]
