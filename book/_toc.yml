format: jb-book
root: intro
chapters:
