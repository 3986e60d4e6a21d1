# The paper's stacking: mid fusion's net trains on the unimodal nets' own training-split
# outputs (experiment=paper); no fold nets.
method: in_sample
evaluate_with: full
