-- Reweighting summary: images, share and weights per rule, and over all train rows (mean weight 1).
WITH per_rule AS (
    SELECT rule, count(*) AS n, avg(weight) AS mean_w, min(weight) AS min_w, max(weight) AS max_w
    FROM reweighting
    GROUP BY rule
    UNION ALL
    SELECT 'ALL', count(*), avg(weight), min(weight), max(weight)
    FROM reweighting
)
SELECT rule, n,
       round(n / (SELECT count(*) FROM reweighting), 4) AS share,
       round(mean_w, 4) AS mean_weight, round(min_w, 4) AS min_weight,
       round(max_w, 4) AS max_weight
FROM per_rule
ORDER BY CASE rule WHEN 'high_entropy_down' THEN 0 WHEN 'wrong_up' THEN 1
                   WHEN 'uncertain_right_up' THEN 2 WHEN 'default' THEN 3 ELSE 4 END;
