# The product of the senses' calibrated class posteriors divided by the prior (n-1) times: the
# Bayes-consistent vote for senses independent given the class (log-probabilities summed,
# minus (n-1) log priors; priors from the training split).
_target_: fillsense.strategies.kinds.Vote
name: product_vote
rule: product
modalities: ${data.modalities}   # every sense of the data; modalities=[..] picks a subset
