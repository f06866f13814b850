"""Field-graph world model (seed 000): belief field, encoder, vectorizer, queries."""
