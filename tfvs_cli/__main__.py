"""``python -m tfvs_cli`` runs the ``tfvs`` command."""

from tfvs_cli.cli.app import main

if __name__ == "__main__":
    main()
