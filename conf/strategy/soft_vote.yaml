# The argmax of the summed class probabilities of the senses.
_target_: fillsense.strategies.kinds.Vote
name: soft_vote
rule: soft
modalities: ${data.modalities}   # every sense of the data; modalities=[..] picks a subset
