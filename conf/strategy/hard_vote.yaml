# One vote per sense; a tie for the most votes is undecided and counts as wrong.
name: hard_vote
kind: vote
rule: hard
modalities: [vision, tactile, proprio]
