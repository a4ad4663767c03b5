% pegs_fit(in_mat, out_txt, pegs_dir): run PeGS2's per-grain solver on single grains.
%
% Our driver, not PeGS code: it calls PeGS2's own solver_original (fetched into
% pegs_dir, never copied into this repository) once per grain and budget, with
% the settings of PeGS2's diskSolve defaults (levenberg-marquardt, MaxFunEvals 400,
% TolFun 0.01, scaling 0.5, maskradius 0.96) and MaxIter = the budget (diskSolve's
% default: 200). diskSolve builds them with MATLAB's optimoptions, which Octave
% lacks: the same fields go through optimset to the optim package's lsqnonlin,
% whose only algorithm is lm_svd_feasible and which ignores MaxFunEvals.
%
% in_mat holds a struct array `grains` (crop: the disk's (2r+1)^2 window masked to
% the disk, as contactDetect crops it; betas: contact angles, rad; rm: radius, m;
% fsigma: N/m; start: force of the flat start, N; id) and `budgets`. One line per
% grain, budget and contact goes to out_txt:
%   id budget k force alpha cpu_seconds wall_seconds
function pegs_fit(in_mat, out_txt, pegs_dir)
  addpath(pegs_dir);
  pkg load optim
  pkg load image
  data = load(in_mat);
  grains = data.grains;
  budgets = data.budgets;
  fid = fopen(out_txt, 'w');
  for g = 1:numel(grains)
    for b = budgets(:)'
      p = struct();
      p.z = numel(grains(g).betas);
      p.fsigma = grains(g).fsigma;
      p.rm = grains(g).rm;
      p.betas = grains(g).betas(:)';
      % solver_original starts each force at 2*forcescale*contactG2s(i)/sum(contactG2s):
      % equal G2 at every contact gives the flat start `start`.
      p.contactG2s = ones(1, p.z);
      p.forcescale = p.z * grains(g).start / 2;
      p.forceImage = grains(g).crop;
      opts.maskradius = 0.96;
      opts.scaling = 0.5;
      opts.fitoptions = optimset('Algorithm', 'levenberg-marquardt', 'MaxIter', b, ...
                                 'MaxFunEvals', 400, 'TolFun', 0.01, 'Display', 'off');
      t0 = cputime(); w0 = tic();
      evalc('out = solver_original(p, opts);');
      cpu = cputime() - t0; wall = toc(w0);
      for k = 1:p.z
        fprintf(fid, '%d %d %d %.10g %.10g %.6f %.6f\n', grains(g).id, b, k, ...
                out.forces(k), out.alphas(k), cpu, wall);
      end
      fflush(fid);
    end
  end
  fclose(fid);
end
