"""The scored offline evaluation of the paper's tables: the protocol of one
run and its export, the resumable sweep and its tables, live and data-set
scores, figures.  Beside the step path: nothing online imports it."""
