# How mid fusion's net gets its training inputs (read by the stacking strategies only; an
# experiment sets it for its whole sweep). cross_fit: out-of-fold outputs, so the net never
# learns from over-confident in-sample predictions: of a unimodal net's own selection folds
# where it was selected on k > 1 folds (unimodal=selected; nothing trains twice, `folds` is
# not used for it), else of `folds` fold nets (folds dealt by the split's rule: whole
# recordings with lifts held out; also under evaluate_with: fold_mean).
method: cross_fit
folds: 5
# What the trained fusion net is evaluated (and predicts) through. full: the unimodal nets
# trained on the whole training split (more data, more confident than the fold nets whose
# outputs it was trained on); fold_mean: the mean of the fold nets' probabilities, the inputs
# it was trained on (docs: training and strategies).
evaluate_with: full
