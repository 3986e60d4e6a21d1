# One vote per sense; a tie for the most votes is undecided and counts as wrong.
_target_: fillsense.strategies.kinds.Vote
name: hard_vote
rule: hard
modalities: ${data.modalities}   # every sense of the data; modalities=[..] picks a subset
