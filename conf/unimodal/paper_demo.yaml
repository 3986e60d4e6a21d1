defaults:
  - paper
  - _self_
# The paper's recipe at the demo's size (experiment=demo and unseen): its nets and fixed epochs,
# but the CNN trained for 20 epochs, not 10. The paper trained it on about 4 times the demo's
# 1,191 samples, so 4 times the optimizer steps; at the demo's size 10 epochs stop it while it is
# still learning (docs/simulator.md: vision with lifts held out 44.6 % at 10 epochs, 54.9 at 20;
# under the paper protocol 49.4 and 71.6, on one dataset). The MLPs converge in the paper's
# epochs at this size.
name: paper_demo
vision:
  epochs: 20
