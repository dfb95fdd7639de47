"""boxgrasp scenes as a BOP dataset and back (docs/bop.md): the export (`export`), the ids
that tie a BOP file to an eval's episodes (`ids`), estimators and results files on a BOP
dataset's images (`eval_bop`), an eval run's estimates as BOP results (`results_out`), and
results files graded by grasping on exported scenes (`grasp_replay`). The file formats
themselves, with no sim, are `perception.bop`."""
