"""``python -m service`` is the ``zenloc`` command."""

from service.cli import app

if __name__ == "__main__":
    app(prog_name="zenloc")
