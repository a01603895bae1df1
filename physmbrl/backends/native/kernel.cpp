// Native kernel of the LNN's closed-form acceleration and its hand-derived adjoint, of the
// whole observation-space RK2 step (with the DLNN's dissipation torque where its Config asks),
// of whole imagined rollouts of behaviour learning (the tanh-Gaussian actor with the LNN's
// step, or with a ReLU-MLP dynamics model's: the DNN), of a ReLU MLP's L1 loss gradient (model
// learning of the DNN and of the reward model), and of model learning and behaviour learning
// end to end (chunks of batches with their clipping and AdamW steps).
//
// Why raw BLAS and one workspace per call.  At the agent's batch of 64 one acceleration is a
// dozen small matrix products and a few passes over (64 x 64) arrays; through ATen each of them
// is an op dispatch, a tensor allocation and often a view (narrow, t()), which together cost
// about as much as the arithmetic.  So inside a call nothing is an ATen op: the matrix products
// call the BLAS torch itself calls (MKL's Fortran sgemm_/dgemm_, exported by the torch CPU
// wheel's libtorch_cpu.so) on raw pointers, everything else is plain loops, and every
// intermediate lives in one buffer per call, carved into pieces (see Carver): the intermediates a
// backward needs in a buffer that a SavedTensors / ImagineSaved object holds until then, the
// rest in a scratch buffer freed at the end of the call.  The only ATen ops of a call allocate
// the tensors it returns.  Where a torch build does not export the BLAS symbols, the products
// fall back to at::mm_out / addmm_ on tensors wrapping the pointers.
//
// Threads.  With torch's intra-op thread count above 1, the LNN step and the imagined rollouts
// (forward and adjoint) split their batch's rows into one chunk per thread and run the chunks in
// parallel, each on single-threaded BLAS and its own pieces of the buffers, the parameters'
// gradients summed in chunk order after (see RowChunks); with one thread nothing changes.
//
// The acceleration computes the quantities of models/lnn/fast.py (acceleration_forward /
// acceleration_backward, same names, same order).  Two things differ only in layout:
//  - the L-net's forward pass and its JVP share each matrix product: the rows [h; h_dot] are
//    stacked into one (2B, H) matrix (the "_both" arrays), and so are their adjoints;
//  - M^{-1} r is a forward/back substitution on L per sample (n is small).
// "<name>_bar" is the adjoint of the forward quantity <name>.  All matrices are row-major; a
// weight W is (out, in).
//
// Parameters arrive in the order of LNN.step_params(): W_0, b_0, ..., W_K, b_K of the L-net,
// then of the V-net; an actor's or a ReLU MLP's as W_0, b_0, ... of its Linear layers.
//
// One extension module, one translation unit; its parts live in csrc/<group>/, one concept per
// header, included below in dependency order (each header also includes the one it builds on):
//   csrc/infra/     blas.h (matrix products), workspace.h (one buffer per call), threads.h (row
//                   chunks), elementwise.h (scalar and SIMD activations), inputs.h (checked tensors,
//                   dense layers);
//   csrc/lnn/       config.h (the LNN's layout), acceleration.h (q'' and its adjoint), dissipation.h
//                   (the DLNN's tau_D), lnn_step.h (the Ralston RK2 step in observation space);
//   csrc/networks/  mlp.h (ReLU MLP), actor.h (tanh-Gaussian actor), mlp_step.h (the DNN's step);
//   csrc/learning/  rollout.h (an imagined rollout and its adjoint), tensor_calls.h (the tensor-level
//                   functions), model_learning.h (chunks of model batches, AdamW), behaviour_heads.h
//                   (lambda-returns and losses), behaviour_learning.h (chunks of behaviour batches).
// This file binds them to Python.

#include "csrc/infra/blas.h"
#include "csrc/infra/workspace.h"
#include "csrc/infra/threads.h"
#include "csrc/infra/elementwise.h"
#include "csrc/infra/inputs.h"
#include "csrc/lnn/config.h"
#include "csrc/lnn/acceleration.h"
#include "csrc/lnn/dissipation.h"
#include "csrc/lnn/lnn_step.h"
#include "csrc/networks/mlp.h"
#include "csrc/networks/actor.h"
#include "csrc/networks/mlp_step.h"
#include "csrc/learning/rollout.h"
#include "csrc/learning/tensor_calls.h"
#include "csrc/learning/model_learning.h"
#include "csrc/learning/behaviour_heads.h"
#include "csrc/learning/behaviour_learning.h"

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "physmbrl: native LNN acceleration (closed form) and its adjoint, the LNN step, imagined rollouts, "
            "a ReLU MLP's L1 loss gradient";
  pybind11::class_<Config>(m, "Config")
      .def(pybind11::init<int64_t, std::vector<int64_t>, std::vector<int64_t>, int64_t, double,
                          std::vector<int64_t>, std::vector<int64_t>>(),
           pybind11::arg("n"), pybind11::arg("prismatic"), pybind11::arg("revolute"), pybind11::arg("n_hidden"),
           pybind11::arg("eps"), pybind11::arg("tril_row"), pybind11::arg("tril_col"))
      .def_readwrite("dissipation", &Config::dissipation,
                     "the DLNN's dissipation in the step, rollout and learning calls: 0 none (the LNN), 1 full, "
                     "2 joint; its parameters follow the L-net's and V-net's")
      .def_readwrite("coulomb", &Config::coulomb, "learned Coulomb terms (their parameter last)")
      .def_readwrite("coulomb_eps", &Config::coulomb_eps, "eps of the Coulomb law f tanh(v / eps)")
      .def_readwrite("diagonal_shift", &Config::diagonal_shift, "diag(L_D) = sqrt(softplus(z + shift))");
  pybind11::class_<SavedTensors>(m, "SavedTensors");
  m.def("forward", &forward, "q'' and the intermediates its backward needs");
  m.def("backward", &backward, "gradients of (q, v, tau, *params)");
  m.def("step_forward", &step_forward, "next observation (Ralston RK2) and the intermediates its backward needs");
  m.def("step_backward", &step_backward, "gradients of (obs, action, *params)");
  pybind11::class_<ImagineSaved>(m, "ImagineSaved");
  m.def("imagine_forward", &imagine_forward, "states (T+1, B, obs), log pi (T, B) of an imagined LNN rollout");
  m.def("imagine_backward", &imagine_backward, "gradients of the actor's parameters");
  m.def("mlp_imagine_forward", &mlp_imagine_forward,
        "states (T+1, B, obs), log pi (T, B) of an imagined rollout of a ReLU-MLP dynamics model");
  m.def("mlp_imagine_backward", &mlp_imagine_backward, "gradients of the actor's parameters");
  m.def("mlp_l1_backward", &mlp_l1_backward,
        "mean L1 loss of a ReLU MLP; its parameters' gradients written into the given tensors");
  m.def("behaviour_heads", &behaviour_heads,
        "losses of behaviour learning on an imagined rollout and their adjoint: ([critic, actor], dS, dlogp); "
        "the critic's gradients written");
  m.def("lnn_behaviour_learning", &lnn_behaviour_learning,
        "k behaviour batches end to end on the LNN (rollout, heads, adjoint, clipping, skip check, AdamW, "
        "target copy): (losses (k, 2) [critic, actor], ok (k), critic updates)");
  m.def("mlp_behaviour_learning", &mlp_behaviour_learning,
        "k behaviour batches end to end on a ReLU-MLP dynamics model: (losses (k, 2), ok (k), critic updates)");
  m.def("lnn_model_learning", &lnn_model_learning,
        "k LNN model-learning batches end to end (losses, clipping, skip check, AdamW): (losses (k, 2), ok (k))");
  m.def("mlp_model_learning", &mlp_model_learning,
        "k ReLU-MLP model-learning batches end to end (losses, clipping, skip check, AdamW): (losses, ok)");
  m.def("parallel_chunks", &parallel_chunks,
        "whether this build runs row chunks in parallel (else there is always one chunk)");
  m.def("row_chunks", &chunk_count,
        "the number of row chunks (threads) a step or rollout call on a batch of B rows uses now (see RowChunks)",
        pybind11::arg("B"));
  m.def("direct_blas", &direct_blas, "whether the matrix products call BLAS directly (else through ATen)");
  m.def("use_direct_blas", [](bool on) { aten_products = !on; },
        "tests: False routes the matrix products through ATen, as on a torch build without BLAS symbols");
  m.def("record_products", [](bool on) {
        std::vector<std::array<int64_t, 3>> done;
        if (recorded_products) done.swap(*recorded_products);
        recorded_products.reset(on ? new std::vector<std::array<int64_t, 3>>() : nullptr);
        return done;
      }, "benchmarks: start (True) or stop (False) recording the (M, N, K) of the kernel's matrix products; "
         "returns those recorded since the last start");
}
