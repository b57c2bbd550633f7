# The book's pages. Notebooks are executed copies at build time (see dimreturn.book).
format: jb-book
root: book/intro
parts:
  - caption: Using the book
    chapters:
      - file: book/how_to_run
      - file: notebooks/budgets
      - file: book/adding_an_experiment
      - file: book/provenance
  - caption: The paper, section by section
    chapters:
      - file: notebooks/preliminaries
      - file: notebooks/diminishing_returns
      - file: notebooks/discrete
      - file: notebooks/target_distributions
      - file: notebooks/target_variance
      - file: notebooks/gradients
      - file: notebooks/discount
      - file: notebooks/model_error
      - file: notebooks/appendix
  - caption: The library
    chapters:
      - file: book/envs
      - file: book/dqn
      - file: book/ensemble
      - file: book/benchmarks
