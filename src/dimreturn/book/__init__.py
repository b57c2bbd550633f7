"""The book: a Jupyter Book of papermill-parameterised notebooks that regenerate the paper.

Its parts, one job each:

:mod:`dimreturn.book.chapters`
    the chapter registry (:data:`CHAPTERS`: every notebook, its grids and promised figures)
    and where the book's files live;
:mod:`dimreturn.book.page`
    the notebook runtime: :func:`setup` and :class:`Page`, which trains what a page's grids
    lack, states the budget and the provenance of its numbers, and shows and saves figures;
:mod:`dimreturn.book.tables`
    the budget tables of the *Budgets* page;
:mod:`dimreturn.book.prose`
    the explanations several pages share, written once;
:mod:`dimreturn.book.driver`
    the build: papermill executes every notebook, Jupyter Book renders them
    (``python -m dimreturn.book``, which is ``dimreturn book``).

This package is what a notebook imports (``from dimreturn import book``; ``book.Page``,
``book.setup``, ``book.budget_table``, ...). It re-exports the runtime, the registry and the
tables, and never imports the driver, so a page opened in Jupyter loads neither papermill nor
Jupyter Book.
"""

from dimreturn.book import prose
from dimreturn.book.chapters import CHAPTER_BY_NAME, CHAPTERS, Chapter, figures_dir, resolve, root
from dimreturn.book.page import Page, RunsFailed, provenance_lines, setup
from dimreturn.book.tables import budget_summary, budget_table, campaign_table, cut_table, grid_table, steps_table

__all__ = ["CHAPTERS", "CHAPTER_BY_NAME", "Chapter", "Page", "RunsFailed", "budget_summary", "budget_table",
           "campaign_table", "cut_table", "figures_dir", "grid_table", "prose", "provenance_lines", "resolve", "root", "setup", "steps_table"]
