# The argmax of the summed class probabilities of the senses.
name: soft_vote
kind: vote
rule: soft
modalities: [vision, tactile, proprio]
