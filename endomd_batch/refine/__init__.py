"""The offline hindsight pass between slam and export (README "Hindsight pass")."""
